"""Linear normal spring (PFC "linear" model), compression positive, never tensile.

k_n = A E / L with A = 2 min(r_i, r_j) * 1 m and L = r_i + r_j (PFC deformability rule);
F_n^l = k_n * delta for overlap delta >= 0. Per-contact history: none.
"""

import jax.numpy as jnp


def normal_stiffness(r_i, r_j, youngs_modulus):
    """k_n [N m-1] for disks of radii r_i, r_j [m] (arrays broadcast elementwise)."""
    return youngs_modulus * 2.0 * jnp.minimum(r_i, r_j) / (r_i + r_j)


def normal_spring_force(overlap, k_n):
    """F_n^l = k_n max(delta, 0) [N]: the spring never pulls."""
    return k_n * jnp.maximum(overlap, 0.0)
