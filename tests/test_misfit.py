"""The misfit between simulated and measured velocity profiles: zero at agreement, penalties where
the simulated flow is too thin, and gradients that agree with finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from inversion.misfit import (
    DEFAULT_MISSING_PENALTY,
    SimulatedProfile,
    dense_layer,
    make_misfit,
    misfit_terms,
    velocity_misfit,
)
from inversion.profiles import VelocityProfile, load_default


@pytest.fixture(scope="module")
def front() -> VelocityProfile:
    return load_default("front")


def _sim_like(measured: VelocityProfile, flow_height: float, scale: float = 1.0):
    """A simulated profile on a finer grid (2 r_bar = 0.08 m bins) that reproduces ``measured``
    exactly at its heights (y scaled by ``scale``), with material up to ``flow_height``."""
    y = np.union1d(np.arange(0.04, 2.8, 0.08), measured.height) * scale
    u = np.interp(y / scale, measured.height, measured.velocity)
    s = np.interp(y / scale, measured.height, measured.velocity_std)
    return SimulatedProfile(
        jnp.asarray(y), jnp.asarray(u), jnp.asarray(s), jnp.asarray(flow_height)
    )


def test_zero_for_identical_profiles(front):
    sim = SimulatedProfile(
        jnp.asarray(front.height),
        jnp.asarray(front.velocity),
        jnp.asarray(front.velocity_std),
        jnp.asarray(2.25),
    )
    assert velocity_misfit(sim, front) == 0.0
    assert make_misfit(front)(_sim_like(front, 2.5)) == pytest.approx(0.0, abs=1e-24)


def test_positive_and_weighted_by_the_spreads(front):
    sim = _sim_like(front, 2.5)
    shifted = sim._replace(velocity=sim.velocity + 1.0)
    chi2, terms = velocity_misfit(shifted, front, floor_m_s=0.5, return_residuals=True)
    assert chi2 > 0
    np.testing.assert_allclose(terms.residual, 1.0, rtol=1e-12)
    sigma2 = 2 * front.velocity_std**2 + 0.5**2  # s_meas^2 + s_sim^2 + floor^2
    np.testing.assert_allclose(chi2, np.mean(1.0 / sigma2), rtol=1e-12)
    # a simulated spread unlike the measured one (0.3 m/s + 0.1 y, linear, so that the
    # interpolation to the measured heights is exact): each spread enters once, in quadrature
    s_sim = 0.3 + 0.1 * sim.height
    other = shifted._replace(velocity_std=s_sim)
    chi2, terms = velocity_misfit(other, front, floor_m_s=0.5, return_residuals=True)
    y, s_meas = np.asarray(front.height), np.asarray(front.velocity_std)
    sigma2 = s_meas**2 + (0.3 + 0.1 * y) ** 2 + 0.5**2
    assert np.max(np.abs(s_meas - (0.3 + 0.1 * y))) > 0.2  # not the measured spread
    np.testing.assert_allclose(terms.sigma, np.sqrt(sigma2), rtol=1e-12)
    np.testing.assert_allclose(chi2, np.mean(1.0 / sigma2), rtol=1e-12)


def test_only_the_dense_layer_counts(front):
    # Points above the dense height (a powder cloud, say) are ignored.
    y = np.concatenate([front.height, [2.5, 3.0]])
    cloud = VelocityProfile(
        y,
        np.concatenate([front.velocity, [60.0, 70.0]]),
        np.concatenate([front.velocity_std, [1.0, 1.0]]),
        source=front.source,
        method=front.method,
        dense_height_m=2.25,
    )
    sim = _sim_like(front, 3.5)
    sim = sim._replace(velocity=sim.velocity + 0.5)
    assert float(velocity_misfit(sim, cloud)) == pytest.approx(float(velocity_misfit(sim, front)))
    assert dense_layer(cloud)[1].shape == (18,)
    # an explicit dense height wins over the metadata
    _, chi2_terms = velocity_misfit(sim, cloud, dense_height_m=1.0, return_residuals=True)
    assert chi2_terms.height.shape == (8,)


def test_missing_dense_height_is_an_error(front):
    bare = VelocityProfile(front.height, front.velocity, front.velocity_std, source="s", method="m")
    with pytest.raises(ValueError, match="no dense-layer height; pass dense_height_m"):
        velocity_misfit(_sim_like(front, 2.5), bare)
    with pytest.raises(ValueError, match="height_mode='relative'; allowed: absolute, normalised"):
        make_misfit(front, height_mode="relative")
    with pytest.raises(ValueError, match="floor_m_s=0.0 m/s must be finite and > 0"):
        make_misfit(front, floor_m_s=0.0)


def test_missing_material_is_penalised_per_point(front):
    # The simulated flow stops at 2.0 m: the measured points at 2.125 and 2.25 m have no
    # simulated material; each contributes the penalty, and still counts in the mean.
    sim = _sim_like(front, 2.0)
    chi2, terms = velocity_misfit(sim, front, return_residuals=True)
    np.testing.assert_array_equal(terms.coverage, (front.height <= 2.0).astype(float))
    np.testing.assert_allclose(terms.contribution[-2:], DEFAULT_MISSING_PENALTY)
    # the covered points agree exactly, so only the two penalties remain
    assert chi2 == pytest.approx((2 * DEFAULT_MISSING_PENALTY) / 18, rel=1e-12)
    assert velocity_misfit(sim, front, missing_penalty=4.0) == pytest.approx(8.0 / 18, rel=1e-12)
    # a thinner simulated flow is never better than a thick enough one
    assert velocity_misfit(_sim_like(front, 2.5), front) < chi2


def test_penalty_ignores_nan_bins_above_the_flow(front):
    sim = _sim_like(front, 2.0)
    empty = sim.height > 2.0
    sim_nan = sim._replace(
        velocity=jnp.where(empty, jnp.nan, sim.velocity),
        velocity_std=jnp.where(empty, jnp.nan, sim.velocity_std),
    )
    assert velocity_misfit(sim_nan, front) == velocity_misfit(sim, front)
    misfit = make_misfit(front)
    grad = jax.grad(misfit)(sim_nan._replace(velocity=sim_nan.velocity + 0.3))
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grad))
    assert np.all(grad.velocity[np.asarray(empty)] == 0)


@pytest.mark.parametrize("height_mode", ["absolute", "normalised"])
def test_no_flow_body_takes_the_penalty_everywhere(front, height_mode):
    sim = _sim_like(front, 2.5)._replace(flow_height=jnp.asarray(jnp.nan))
    misfit = make_misfit(front, height_mode=height_mode, coverage_ramp_m=0.1)
    chi2, grad = jax.value_and_grad(misfit)(sim)
    assert chi2 == DEFAULT_MISSING_PENALTY
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grad))


def test_coverage_ramp_is_continuous_in_flow_height(front):
    misfit = make_misfit(front, coverage_ramp_m=0.125)
    base = _sim_like(front, 2.5)
    chi2 = np.array([misfit(base._replace(flow_height=h)) for h in np.linspace(1.9, 2.4, 41)])
    assert np.all(np.diff(chi2) <= 1e-12)  # more material, less penalty
    assert np.max(np.abs(np.diff(chi2))) < 0.06  # no jumps of a whole penalty / K (= 0.5)
    assert jax.grad(misfit)(base._replace(flow_height=jnp.asarray(2.2))).flow_height < 0


def test_normalised_mode_compares_shapes(front):
    # A flow twice as thick with the same shape in y/H: no misfit when normalised, and the
    # absolute comparison sees the different profile.
    sim = _sim_like(front, 4.5, scale=2.0)
    assert velocity_misfit(sim, front, height_mode="normalised") == pytest.approx(0, abs=1e-20)
    assert velocity_misfit(sim, front) > 1.0
    thin = _sim_like(front, 1.125, scale=0.5)
    _, terms = velocity_misfit(thin, front, height_mode="normalised", return_residuals=True)
    assert np.all(terms.coverage == 1) and terms.chi2 == pytest.approx(0, abs=1e-20)


def test_keeps_float32(front):
    sim = jax.tree.map(lambda a: a.astype(jnp.float32), _sim_like(front, 2.5))
    assert make_misfit(front)(sim).dtype == jnp.float32


@pytest.mark.parametrize("height_mode", ["absolute", "normalised"])
def test_gradient_matches_central_differences(front, height_mode):
    rng = np.random.default_rng(0)
    sim = _sim_like(front, 2.2)
    sim = sim._replace(  # away from the minimum, with some texture
        velocity=sim.velocity * (1 + 0.2 * rng.standard_normal(sim.height.shape)) + 0.7,
        velocity_std=sim.velocity_std * (1 + 0.2 * rng.standard_normal(sim.height.shape)),
    )
    misfit = make_misfit(front, height_mode=height_mode)
    grad = jax.grad(misfit)(sim)
    eps = 1e-6
    for leaf in ("velocity", "velocity_std"):
        x0 = np.asarray(getattr(sim, leaf))
        fd = np.empty_like(x0)
        for i in range(x0.size):
            e = np.zeros_like(x0)
            e[i] = eps
            up = misfit(sim._replace(**{leaf: jnp.asarray(x0 + e)}))
            down = misfit(sim._replace(**{leaf: jnp.asarray(x0 - e)}))
            fd[i] = (up - down) / (2 * eps)
        g = np.asarray(getattr(grad, leaf))
        assert np.count_nonzero(g) >= 10, leaf
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)), err_msg=leaf)


def test_terms_shapes(front):
    terms = misfit_terms(_sim_like(front, 2.5), front)
    assert all(a.shape == (18,) for a in terms[1:]) and terms.chi2.shape == ()
    with pytest.raises(ValueError, match="flow_height must be a scalar"):
        misfit_terms(_sim_like(front, 2.5)._replace(flow_height=jnp.ones(1)), front)
