"""Misfit between a simulated velocity profile and a measured one (docs/MODEL.md §12).

``chi2 = (1/K') sum_k [c_k (u_sim(y_k) - u_k)^2 / sigma_k^2 + (1 - c_k) P]`` over the K'
measured points at or below the dense-layer height, with ``sigma_k^2 = s_k^2 + s_sim(y_k)^2
+ floor^2`` [m2 s-2], c_k the coverage (1 where the simulated column has material at y_k) and
P the missing-material penalty. Heights in m, velocities in m/s. Differentiable with respect
to every leaf of :class:`SimulatedProfile`. The choices (floor, penalty, height modes, empty
bins) are listed, and asserted by tests/test_misfit.py, in docs/MODEL.md §12.

Example::

    misfit = make_misfit(load_default("front"))  # inversion.profiles; compiled on first call
    chi2 = misfit(SimulatedProfile(p.y, p.velocity_x, p.velocity_x_std, p.flow_height))
    dchi2_du = jax.grad(misfit)(SimulatedProfile(y, u, s, h)).velocity  # [M]
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from inversion.profiles import VelocityProfile
from snowjax.state import on_device

__all__ = [
    "simulated_profile",
    "DEFAULT_FLOOR_M_S",
    "DEFAULT_MISSING_PENALTY",
    "HeightMode",
    "MisfitTerms",
    "SimulatedProfile",
    "dense_layer",
    "make_misfit",
    "misfit_terms",
    "velocity_misfit",
]

HeightMode = Literal["absolute", "normalised"]
_HEIGHT_MODES = ("absolute", "normalised")

DEFAULT_FLOOR_M_S = 0.5
"""m/s, the default uncertainty floor added in quadrature to sigma_k."""

DEFAULT_MISSING_PENALTY = 9.0
"""The default per-point penalty for a measured point above the simulated flow (a 3-sigma miss)."""

# Tolerance on "y_k <= H_dense", so that a dense height written as 2.25 keeps the point at 2.25.
_DENSE_TOL_M = 1e-9


class SimulatedProfile(NamedTuple):
    """A simulated, coarse-grained velocity profile (a PyTree).

    Attributes:
      height: [M] m, bin centres above ground, strictly increasing.
      velocity: [M] m/s, mean downslope velocity (NaN allowed in empty bins).
      velocity_std: [M] m/s, its spread over time and x (NaN allowed in empty bins).
      flow_height: [] m, height of the top of the simulated material.
    """

    height: jax.Array
    velocity: jax.Array
    velocity_std: jax.Array
    flow_height: jax.Array


def simulated_profile(p) -> SimulatedProfile:
    """The misfit's view of a recording's profiles ``p`` (height, velocity, velocity_std [M],
    flow_height [])."""
    return SimulatedProfile(*on_device((p.height, p.velocity, p.velocity_std, p.flow_height)))


class MisfitTerms(NamedTuple):
    """Per-point terms of the misfit, over the K' measured points of the dense layer.

    Attributes:
      chi2: [] the misfit (mean of ``contribution``).
      height: [K'] m, the measured heights compared.
      residual: [K'] m/s, u_sim(y_k) - u_k (meaningless where ``coverage`` is 0).
      sigma: [K'] m/s, sqrt(s_k^2 + s_sim(y_k)^2 + floor^2).
      contribution: [K'] c_k (residual / sigma)^2 + (1 - c_k) P.
      coverage: [K'] in [0, 1], c_k: 1 where the simulated column has material.
    """

    chi2: jax.Array
    height: jax.Array
    residual: jax.Array
    sigma: jax.Array
    contribution: jax.Array
    coverage: jax.Array


def dense_layer(
    measured: VelocityProfile, dense_height_m: float | None = None
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """The dense layer of a measured profile: (H_dense m, heights [K'] m, velocity [K'] m/s,
    velocity_std [K'] m/s), the points with height <= H_dense.

    H_dense is ``dense_height_m`` if given, else the profile's ``dense_height_m`` metadata.

    Raises:
      ValueError: if neither gives a dense height, if it is not > 0, or if no measured point lies
        at or below it.
    """
    where = f"profile {measured.name!r}" if measured.name else "profile"
    h_dense = dense_height_m if dense_height_m is not None else measured.dense_height_m
    if h_dense is None:
        raise ValueError(
            f"{where}: no dense-layer height; pass dense_height_m=<m> or give the profile a "
            "'dense_height_m' metadata entry (load_profile(..., dense_height_m=...))"
        )
    h_dense = float(h_dense)
    if not (np.isfinite(h_dense) and h_dense > 0):
        raise ValueError(f"{where}: dense height {h_dense!r} m must be finite and > 0")
    keep = measured.height <= h_dense + _DENSE_TOL_M
    if not keep.any():
        raise ValueError(
            f"{where}: no measured height at or below the dense height {h_dense!r} m (lowest "
            f"measured height {measured.height[0]!r} m)"
        )
    return (
        h_dense,
        np.asarray(measured.height[keep]),
        np.asarray(measured.velocity[keep]),
        np.asarray(measured.velocity_std[keep]),
    )


def _check_options(
    height_mode: str, floor_m_s: float, missing_penalty: float, coverage_ramp_m: float
) -> None:
    if height_mode not in _HEIGHT_MODES:
        raise ValueError(f"height_mode={height_mode!r}; allowed: {', '.join(_HEIGHT_MODES)}")
    if not (np.isfinite(floor_m_s) and floor_m_s > 0):
        raise ValueError(f"floor_m_s={floor_m_s!r} m/s must be finite and > 0")
    if not (np.isfinite(missing_penalty) and missing_penalty >= 0):
        raise ValueError(f"missing_penalty={missing_penalty!r} must be finite and >= 0")
    if not (np.isfinite(coverage_ramp_m) and coverage_ramp_m >= 0):
        raise ValueError(f"coverage_ramp_m={coverage_ramp_m!r} m must be finite and >= 0")


def _check_sim(sim: SimulatedProfile) -> None:
    shapes = [jnp.shape(a) for a in (sim.height, sim.velocity, sim.velocity_std)]
    if len(shapes[0]) != 1 or any(s != shapes[0] for s in shapes):
        raise ValueError(
            "simulated height, velocity and velocity_std must all have shape [M], got "
            f"{shapes[0]}, {shapes[1]}, {shapes[2]}"
        )
    if shapes[0][0] < 1:
        raise ValueError("simulated profile is empty (M = 0)")
    if jnp.shape(sim.flow_height) != ():
        raise ValueError(
            f"simulated flow_height must be a scalar [] m, got shape {jnp.shape(sim.flow_height)}"
        )


def _fill_invalid(values: jax.Array, valid: jax.Array) -> jax.Array:
    """values[i] where valid[i]; else the last valid value before i, or, before the first valid
    bin, the first valid value (values[0] if none is valid). A gather: differentiable."""
    idx = jnp.arange(values.shape[0])
    last = jax.lax.cummax(jnp.where(valid, idx, -1), axis=0)
    first = jnp.argmax(valid)
    return values[jnp.where(last < 0, first, last)]


def misfit_terms(
    sim: SimulatedProfile,
    measured: VelocityProfile,
    *,
    height_mode: HeightMode = "absolute",
    floor_m_s: float = DEFAULT_FLOOR_M_S,
    missing_penalty: float = DEFAULT_MISSING_PENALTY,
    coverage_ramp_m: float = 0.0,
    dense_height_m: float | None = None,
) -> MisfitTerms:
    """The misfit and its per-point terms (the formula and choices: docs/MODEL.md §12).

    Args:
      sim: the simulated profile; its arrays may be traced (jit/grad/vmap over them).
      measured: the measured profile (concrete numpy data, not traced).
      height_mode: "absolute" (same height above ground, missing-material penalty) or
        "normalised" (same y / H).
      floor_m_s: m/s, > 0, added in quadrature to the combined spread.
      missing_penalty: >= 0, contribution of a measured point with no simulated material.
      coverage_ramp_m: m, >= 0; 0 gives a step coverage, > 0 a linear ramp of that width.
      dense_height_m: m, the dense-layer height; default the profile's ``dense_height_m``.

    Returns:
      MisfitTerms, computed in the simulated velocity's floating dtype.
    """
    _check_options(height_mode, floor_m_s, missing_penalty, coverage_ramp_m)
    _check_sim(sim)
    h_dense, y_k, u_k, s_k = dense_layer(measured, dense_height_m)
    options = (h_dense, float(floor_m_s), float(missing_penalty), float(coverage_ramp_m))
    return _terms(sim, y_k, u_k, s_k, *options, height_mode=height_mode)


@partial(jax.jit, static_argnames=("height_mode",))
def _terms(
    sim: SimulatedProfile,
    y_k: jax.Array,
    u_k: jax.Array,
    s_k: jax.Array,
    h_dense: float,
    floor_m_s: float,
    missing_penalty: float,
    coverage_ramp_m: float,
    *,
    height_mode: str,
) -> MisfitTerms:
    """The arithmetic of :func:`misfit_terms`. Compiled once per height_mode, array shapes and
    dtype: the numeric options are traced, so changing them does not recompile."""
    dtype = jnp.result_type(sim.velocity)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    y_sim = jnp.asarray(sim.height, dtype)
    u_raw = jnp.asarray(sim.velocity, dtype)
    s_raw = jnp.asarray(sim.velocity_std, dtype)
    h_sim = jnp.asarray(sim.flow_height, dtype)
    y_k = jnp.asarray(y_k, dtype)
    u_k = jnp.asarray(u_k, dtype)
    s_k = jnp.asarray(s_k, dtype)

    # A non-finite or non-positive flow height (no flow body found) means no material at all.
    h_ok = jnp.isfinite(h_sim) & (h_sim > 0)
    h_safe = jnp.where(h_ok, h_sim, 1.0)  # NaN never reaches the arithmetic
    # Bins with material: at or below the flow height, finite mean and spread.
    valid = (y_sim <= h_safe) & h_ok & jnp.isfinite(u_raw) & jnp.isfinite(s_raw)
    u_safe = jnp.where(valid, u_raw, 0.0)  # non-finite values never reach the arithmetic
    s_safe = jnp.where(valid, s_raw, 0.0)
    u_fill = _fill_invalid(u_safe, valid)
    s_fill = _fill_invalid(s_safe, valid)

    if height_mode == "absolute":
        x_k, x_sim = y_k, y_sim
        step = (y_k <= h_safe).astype(dtype)
        has_ramp = coverage_ramp_m > 0
        width = jnp.where(has_ramp, coverage_ramp_m, 1.0)  # no 0/0 in the unused branch
        ramp = jnp.clip(0.5 + (h_safe - y_k) / width, 0.0, 1.0)
        coverage = jnp.where(h_ok, jnp.where(has_ramp, ramp, step), 0.0)
    else:
        x_k = y_k / h_dense
        x_sim = y_sim / h_safe
        coverage = jnp.where(h_ok, jnp.ones_like(y_k), 0.0)

    u_at = jnp.interp(x_k, x_sim, u_fill)
    s_at = jnp.interp(x_k, x_sim, s_fill)
    residual = u_at - u_k
    sigma2 = s_k**2 + s_at**2 + floor_m_s**2
    contribution = coverage * residual**2 / sigma2 + (1.0 - coverage) * missing_penalty
    return MisfitTerms(
        chi2=jnp.mean(contribution),
        height=y_k,
        residual=residual,
        sigma=jnp.sqrt(sigma2),
        contribution=contribution,
        coverage=coverage,
    )


def velocity_misfit(
    sim: SimulatedProfile,
    measured: VelocityProfile,
    *,
    height_mode: HeightMode = "absolute",
    floor_m_s: float = DEFAULT_FLOOR_M_S,
    missing_penalty: float = DEFAULT_MISSING_PENALTY,
    coverage_ramp_m: float = 0.0,
    dense_height_m: float | None = None,
    return_residuals: bool = False,
) -> jax.Array | tuple[jax.Array, MisfitTerms]:
    """chi2 [] of ``sim`` against ``measured``; with ``return_residuals=True`` also the
    :class:`MisfitTerms` (per-point residuals). Arguments as :func:`misfit_terms`."""
    terms = misfit_terms(
        sim,
        measured,
        height_mode=height_mode,
        floor_m_s=floor_m_s,
        missing_penalty=missing_penalty,
        coverage_ramp_m=coverage_ramp_m,
        dense_height_m=dense_height_m,
    )
    return (terms.chi2, terms) if return_residuals else terms.chi2


def make_misfit(
    measured: VelocityProfile,
    *,
    height_mode: HeightMode = "absolute",
    floor_m_s: float = DEFAULT_FLOOR_M_S,
    missing_penalty: float = DEFAULT_MISSING_PENALTY,
    coverage_ramp_m: float = 0.0,
    dense_height_m: float | None = None,
) -> Callable[[SimulatedProfile], jax.Array]:
    """A pure function ``sim -> chi2 []`` closing over ``measured`` and the options.

    The options and the dense layer are checked here, once. The arithmetic is ``jax.jit``-
    compiled (once per height mode, array shapes and dtype, shared with
    :func:`velocity_misfit`); the
    function can be jitted, vmapped and differentiated (``jax.grad``) with respect to any leaf of
    the SimulatedProfile.
    """
    _check_options(height_mode, floor_m_s, missing_penalty, coverage_ramp_m)
    h_dense, y_k, u_k, s_k = dense_layer(measured, dense_height_m)
    options = (h_dense, float(floor_m_s), float(missing_penalty), float(coverage_ramp_m))

    def misfit(sim: SimulatedProfile) -> jax.Array:
        _check_sim(sim)
        return _terms(sim, y_k, u_k, s_k, *options, height_mode=height_mode).chi2

    return misfit
