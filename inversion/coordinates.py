"""The fit's coordinates: u = (ln eta_a, ln eta_f, logit((mu_g - lo) / (hi - lo))).

Any u is a valid parameter set, so the optimiser runs unconstrained.

Example::

    u = to_unconstrained([[1.0, 1.0, 0.5]]); theta = to_physical(u)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["to_unconstrained", "to_physical", "jacobian_diag"]


def to_unconstrained(theta, mu_bounds=(0.05, 1.0)):
    """(eta_a, eta_f, mu_g) [..., 3] -> u [..., 3]."""
    theta = np.asarray(theta, float)
    lo, hi = mu_bounds
    x = (theta[..., 2] - lo) / (hi - lo)
    return np.stack([np.log(theta[..., 0]), np.log(theta[..., 1]), np.log(x / (1.0 - x))], -1)


def to_physical(u, mu_bounds=(0.05, 1.0)):
    """u [..., 3] -> (eta_a, eta_f, mu_g) [..., 3]; a JAX array stays one (traceable, as the
    AD estimator needs), anything else becomes a float64 NumPy array."""
    xp = jnp if isinstance(u, jax.Array) else np
    u = u if xp is jnp else np.asarray(u, float)
    lo, hi = mu_bounds
    s = 1.0 / (1.0 + xp.exp(-u[..., 2]))
    return xp.stack([xp.exp(u[..., 0]), xp.exp(u[..., 1]), lo + (hi - lo) * s], -1)


def jacobian_diag(u, mu_bounds=(0.05, 1.0)):
    """d theta / d u [..., 3] (the map is diagonal)."""
    u = np.asarray(u, float)
    lo, hi = mu_bounds
    s = 1.0 / (1.0 + np.exp(-u[..., 2]))
    return np.stack([np.exp(u[..., 0]), np.exp(u[..., 1]), (hi - lo) * s * (1.0 - s)], -1)
