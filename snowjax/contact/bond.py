"""2D linear parallel bond (PFC), acting in parallel with the linear contact.

Geometry: R_b = min(r_i, r_j); A_b = 2 R_b * 1 m; I_b = (2/3) R_b^3 * 1 m.
Stiffness per area: kb_n = E_b / (r_i + r_j), kb_s = kb_n / kappa.
History (per contact, from zero at formation, incremental):
  Fb_n -= kb_n A_b du_n   (du_n = v_n dt, opening positive; Fb_n > 0 is compression)
  Fb_s -= kb_s A_b du_s
  M_b  -= kb_n I_b (omega_i - omega_j) dt     (moment acting on disk i; -M_b acts on j)
Stresses: sigma = -Fb_n / A_b + beta_m |M_b| R_b / I_b (tension positive; beta_m = 1 unless
Config.bond_moment_factor says otherwise), tau = |Fb_s| / A_b.
Breakage (exact rule): sigma >= sigma_b or tau >= tau_b = ratio * sigma_b.
"""

from typing import NamedTuple

import jax.numpy as jnp


class BondGeometry(NamedTuple):
    radius: object  # R_b [m]
    area: object  # A_b [m2]
    inertia: object  # I_b [m4]
    k_n: object  # kb_n A_b [N m-1]
    k_s: object  # kb_s A_b [N m-1]
    k_rot: object  # kb_n I_b [N m rad-1]


def bond_geometry(r_i, r_j, bond_youngs_modulus, stiffness_ratio) -> BondGeometry:
    radius = jnp.minimum(r_i, r_j)
    area = 2.0 * radius
    inertia = (2.0 / 3.0) * radius**3
    kbn = bond_youngs_modulus / (r_i + r_j)
    kbs = kbn / stiffness_ratio
    return BondGeometry(radius, area, inertia, kbn * area, kbs * area, kbn * inertia)


def bond_increment(fb_n, fb_s, m_b, geom: BondGeometry, v_n, v_t, omega_i, omega_j, dt):
    """Incremental update of the bond's normal force, shear force and moment."""
    fb_n = fb_n - geom.k_n * v_n * dt
    fb_s = fb_s - geom.k_s * v_t * dt
    m_b = m_b - geom.k_rot * (omega_i - omega_j) * dt
    return fb_n, fb_s, m_b


def bond_stresses(fb_n, fb_s, m_b, geom: BondGeometry, moment_factor=1.0):
    """(sigma, tau) [Pa]: maximum tensile stress (tension positive) and mean shear stress;
    ``moment_factor`` scales the bending term (PFC's moment contribution factor, 1 by default)."""
    sigma = -fb_n / geom.area + moment_factor * jnp.abs(m_b) * geom.radius / geom.inertia
    tau = jnp.abs(fb_s) / geom.area
    return sigma, tau
