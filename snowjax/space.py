"""Periodic-in-x, free-in-y space for the inclined strip, built on ``jax_md.space``.

The x component uses jax-md's periodic displacement and shift (period L); y is free (the
ground is at y = 0 and there is no top boundary). Signatures follow jax-md:
``displacement_fn(Ra, Rb) -> Ra - Rb`` (minimum image in x) and ``shift_fn(R, dR)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["StripSpace", "strip"]


class StripSpace(NamedTuple):
    displacement: callable
    shift: callable
    wrap: callable  # minimum image of an x difference [m]


def strip(length: float, use_jax_md_wrap: bool = False) -> StripSpace:
    """Space of a strip periodic in x with period ``length`` [m], free in y.

    Works on single vectors and on arrays of vectors ([..., 2]). With ``use_jax_md_wrap`` the
    x component uses ``jax_md.space.periodic_displacement`` / ``periodic_shift`` verbatim; by
    default the same minimum image written with ``round`` / ``floor`` instead of ``jnp.mod``,
    which is much faster on CPU (docs/PERFORMANCE.md, "Earlier measurements"). Both agree to
    rounding (tests/test_space.py).

    Example::

        space = strip(3.2)
        space.displacement(jnp.array([0.1, 1.0]), jnp.array([3.1, 0.5]))  # [0.2, 0.5] m
    """
    if use_jax_md_wrap:
        from jax_md import space as jmd_space  # lazy: jax_md's import is slow (packing.py)

        def wrap_dx(dx):
            return jmd_space.periodic_displacement(length, dx)

        def wrap_x(x):
            return jmd_space.periodic_shift(length, x, 0.0)

    else:

        def wrap_dx(dx):
            return dx - length * jnp.round(dx / length)

        def wrap_x(x):
            return x - length * jnp.floor(x / length)

    def displacement(Ra, Rb, **unused):
        dR = Ra - Rb
        return jnp.stack([wrap_dx(dR[..., 0]), dR[..., 1]], axis=-1)

    def shift(R, dR, **unused):
        return jnp.stack([wrap_x(R[..., 0] + dR[..., 0]), R[..., 1] + dR[..., 1]], axis=-1)

    return StripSpace(displacement, shift, wrap_dx)
