"""Pair interactions: the contact laws of :mod:`snowjax.contact` mapped over all pair slots.

For a pair (i, j) with centre distance d and unit normal n = (x_i - x_j) / d (minimum image in
x), tangent t = (-n_y, n_x), overlap delta = r_i + r_j - d and contact point at mid-overlap
(lever arms a_i = r_i - delta/2, a_j = r_j - delta/2), the relative velocity of i with respect
to j at the contact point is

    v_rel = (v_i - v_j) - (a_i omega_i + a_j omega_j) t,   v_n = v_rel . n,  v_t = v_rel . t.

The force on i is F = F_n n + F_s t (and -F on j); the torques are -a_i F_s on i and -a_j F_s
on j, plus the bond moment M_b on i and -M_b on j. This conserves linear momentum exactly and
angular momentum exactly (the lever arms add up to d).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .contact import (
    bond_geometry,
    bond_increment,
    bond_stresses,
    coulomb_shear,
    dashpot_coefficient,
    normal_spring_force,
    normal_stiffness,
    reduced_mass,
    shear_stiffness,
)
from .params import Config, Params
from .state import ContactHistory, System

__all__ = ["BOND_FLOOR", "PairResult", "pair_interactions", "safe_norm"]

BOND_FLOOR = 1e-6
"""Bond states at or below this are set to 0 (broken); see :func:`pair_interactions`."""


def safe_norm(v, eps):
    """|v| along the last axis, with a finite gradient at v = 0."""
    sq = jnp.sum(v * v, axis=-1)
    ok = sq > eps * eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), eps)


class PairResult(NamedTuple):
    history: ContactHistory  # updated history [C]
    force: object  # [C, 2] force on i from j (contact + bond) [N]
    torque_i: object  # [C] N m
    torque_j: object  # [C] N m
    branch: object  # [C, 2] x_i - x_j (minimum image) [m]
    touching: object  # [C] bool, overlap > 0
    active: object  # [C] bool, touching or bonded
    normal_force: object  # [C] total normal force of the linear contact [N]
    shear_force: object  # [C] total shear force of the linear contact [N]
    sliding: object  # [C] bool
    overlap: object  # [C] m
    sigma: object  # [C] bond tensile stress [Pa]
    tau: object  # [C] bond shear stress [Pa]
    overlap_ratio: object  # [C] overlap / min(r_i, r_j)


def pair_interactions(position, velocity, omega, history: ContactHistory, pairs, system: System,
                      params: Params, config: Config, rule, displacement) -> PairResult:
    """Evaluate every pair slot and advance its history by one time step.

    Args:
      position [N,2] m, velocity [N,2] m s-1, omega [N] rad s-1: disks at time t (velocities at
        t - dt/2, leapfrog). history: ContactHistory [C]. pairs [2, C] int (index N = empty).
      rule: a bond rule (:mod:`snowjax.rules`).
    """
    dt = config.dt
    dtype = position.dtype
    n = position.shape[0]
    i, j = pairs[0], pairs[1]
    valid = i < n
    # One gather per pair end of all per-disk data: far fewer kernels than one gather per
    # field (on CPU each kernel launch costs a few microseconds).
    packed = jnp.concatenate(
        [position, velocity, omega[:, None], system.radius[:, None], system.mass[:, None],
         system.mobile[:, None].astype(dtype)], axis=1)
    packed = jnp.concatenate([packed, packed[:1]], axis=0)  # row n: harmless padding target
    a, b = packed[i], packed[j]
    pos_i, pos_j = a[:, 0:2], b[:, 0:2]
    vel_i, vel_j = a[:, 2:4], b[:, 2:4]
    om_i, om_j = a[:, 4], b[:, 4]
    r_i, r_j = a[:, 5], b[:, 5]
    m_i, m_j = a[:, 6], b[:, 6]
    mob_i, mob_j = a[:, 7] > 0.5, b[:, 7] > 0.5
    ground = ~(mob_i & mob_j)

    branch = displacement(pos_i, pos_j)
    dist = safe_norm(branch, 1e-9)
    nrm = branch / dist[:, None]
    tan = jnp.stack([-nrm[:, 1], nrm[:, 0]], axis=-1)
    overlap = r_i + r_j - dist
    touching = (overlap > 0) & valid
    arm_i = r_i - 0.5 * overlap
    arm_j = r_j - 0.5 * overlap

    v_rel = (vel_i - vel_j) - (arm_i * om_i + arm_j * om_j)[:, None] * tan
    v_n = jnp.sum(v_rel * nrm, axis=-1)
    v_t = jnp.sum(v_rel * tan, axis=-1)

    # --- linear contact ---------------------------------------------------------------------
    k_n = normal_stiffness(r_i, r_j, params.youngs_modulus)
    k_s = shear_stiffness(k_n, params.stiffness_ratio)
    if config.ground_damping_mass == "harmonic":
        m_c = reduced_mass(m_i, m_j)
    else:  # "ball": the mobile disk's own mass against the fixed ground
        m_c = jnp.where(ground, jnp.where(mob_i, m_i, m_j), reduced_mass(m_i, m_j))
    fn_spring = jnp.where(touching, normal_spring_force(overlap, k_n), 0.0)
    fn_damp = -dashpot_coefficient(params.damping_normal, m_c, k_n) * v_n
    fn = jnp.where(touching, fn_spring + fn_damp, 0.0)
    if config.dp_mode in (1, 3):
        fn = jnp.maximum(fn, 0.0)

    mu = jnp.where(ground, params.ground_friction, params.friction)
    fs_spring, sliding = coulomb_shear(history.shear, k_s, v_t, dt, mu, fn_spring)
    fs_spring = jnp.where(touching, fs_spring, 0.0)  # the spring resets when the contact opens
    sliding = sliding & touching
    fs_damp = -dashpot_coefficient(params.damping_shear, m_c, k_s) * v_t
    if config.dp_mode in (2, 3):
        fs_damp = jnp.where(sliding, 0.0, fs_damp)
    fs = jnp.where(touching, fs_spring + fs_damp, 0.0)

    # --- parallel bond ----------------------------------------------------------------------
    geom = bond_geometry(r_i, r_j, params.bond_youngs_modulus, params.stiffness_ratio)
    fb_n, fb_s, m_b = bond_increment(history.bond_normal, history.bond_shear, history.bond_moment,
                                     geom, v_n, v_t, om_i, om_j, dt)
    sigma, tau = bond_stresses(fb_n, fb_s, m_b, geom)
    sigma_b = params.bond_strength
    tau_b = params.shear_strength_ratio * params.bond_strength
    kept = jnp.minimum(history.bond, rule.survival(sigma, tau, sigma_b, tau_b))
    kept = jnp.where(valid, kept, 0.0)
    contact_force = jnp.sqrt(fn * fn + fs * fs)
    can_bond = touching & ~ground
    formed = jnp.where(can_bond, rule.formation(contact_force, params.bond_force), 0.0)
    # Bond states below BOND_FLOOR are broken (exactly 0). The smooth rules' logistic tails never
    # reach 0 in floating point, and a remnant of 1e-31 would keep a separated pair "bonded"
    # (and trip the lost-bond check at the next rebuild) while carrying no load. The exact rule
    # (states 0 or 1) is unaffected; the dropped contributions are below 1e-6 of a bond.
    kept = jnp.where(kept > BOND_FLOOR, kept, 0.0)
    formed = jnp.where(formed > BOND_FLOOR, formed, 0.0)
    bond = jnp.maximum(kept, formed)
    # Forces applied now: the surviving fraction of the beam. The stored beam load is rescaled
    # so that a newly formed fraction starts from zero load.
    fb_n_now, fb_s_now, m_b_now = kept * fb_n, kept * fb_s, kept * m_b
    live = bond > 0.0  # i.e. > BOND_FLOOR: kept / bond stays finite, and so do its derivatives
    scale = jnp.where(live, kept / jnp.where(live, bond, 1.0), 0.0)
    new_history = ContactHistory(
        shear=fs_spring,
        bond=bond.astype(dtype),
        bond_normal=(scale * fb_n).astype(dtype),
        bond_shear=(scale * fb_s).astype(dtype),
        bond_moment=(scale * m_b).astype(dtype),
    )

    f_normal = fn + fb_n_now
    f_shear = fs + fb_s_now
    force = f_normal[:, None] * nrm + f_shear[:, None] * tan
    force = jnp.where(valid[:, None], force, 0.0)
    torque_i = jnp.where(valid, -arm_i * f_shear + m_b_now, 0.0)
    torque_j = jnp.where(valid, -arm_j * f_shear - m_b_now, 0.0)
    active = touching | (bond > 0)
    return PairResult(new_history, force, torque_i, torque_j, branch, touching, active, fn, fs,
                      sliding, jnp.where(valid, overlap, 0.0), sigma, tau,
                      jnp.where(valid, overlap / jnp.minimum(r_i, r_j), 0.0))
