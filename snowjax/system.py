"""Construction of a :class:`snowjax.state.System` from radii."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .params import Config, ParameterError
from .state import System

__all__ = ["make_system"]


def make_system(radii, mobile, config: Config) -> System:
    """Per-disk mass m = rho pi r^2 * 1 m and inertia I = m r^2 / 2.

    Args:
      radii [N] m (all > 0); mobile [N] bool (False: fixed ground disk).
    """
    radii = np.asarray(radii, dtype=np.float64)
    if radii.ndim != 1 or radii.size == 0:
        raise ParameterError(f"radii must be a non-empty 1D array, got shape {radii.shape}")
    if not np.all(np.isfinite(radii)) or np.any(radii <= 0):
        bad = radii[~(np.isfinite(radii) & (radii > 0))][0]
        raise ParameterError(f"every radius must be a positive finite length in m, got {bad}")
    mobile = np.asarray(mobile, dtype=bool)
    if mobile.shape != radii.shape:
        raise ParameterError(f"mobile mask shape {mobile.shape} != radii shape {radii.shape}")
    dtype = jnp.dtype(config.dtype)
    mass = config.density * math.pi * radii**2
    inertia = 0.5 * mass * radii**2
    return System(jnp.asarray(radii, dtype), jnp.asarray(mass, dtype),
                  jnp.asarray(inertia, dtype), jnp.asarray(mobile))
