"""Incremental shear spring with Coulomb slip (PFC linear model).

History: the scalar shear force F_s along the contact tangent t (2D: a scalar rotates with the
contact frame automatically). Trial F_s* = F_s - k_s du_s with du_s = v_t dt the tangential
relative displacement increment; if |F_s*| > mu F_n^l the contact slides and
F_s = mu F_n^l sign(F_s*). k_s = k_n / kappa.
"""

import jax.numpy as jnp


def shear_stiffness(k_n, stiffness_ratio):
    return k_n / stiffness_ratio


def coulomb_shear(shear_force, k_s, tangential_velocity, dt, mu, normal_spring):
    """Returns (new shear spring force [N], sliding flag)."""
    trial = shear_force - k_s * tangential_velocity * dt
    limit = mu * normal_spring
    sliding = jnp.abs(trial) > limit
    capped = jnp.where(sliding, jnp.sign(trial) * limit, trial)
    return capped, sliding
