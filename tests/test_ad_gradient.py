"""The fit's AD gradient estimator (inversion.ad_gradient): the windowed tangents equal finite
differences of the same windows, the aggregation is unbiased with an honest standard error on a
quadratic surrogate of the misfit, and ``fit --gradient ad`` runs and records its estimates."""

import dataclasses
import json
import math

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from inversion.ad_gradient import WindowedTangents, pair_mean_gradient
from inversion.coordinates import to_unconstrained
from inversion.fit import Evaluator, fit
from inversion.profiles import load_default
from snowjax.cli import app, small_fit_settings


@pytest.fixture(scope="module")
def flow():
    """A small fp64 column flowed 0.3 s at (1, 1, 0.5) (smooth rule): its Evaluator, u, state."""
    base, spec = small_fit_settings()
    # the XLA step: its tangent is the one every kernel uses (snowjax.step._native_jvp), and a
    # finite difference must difference the function that is differentiated. The native
    # step's primal differs by round-off that the window amplifies (3.8e-5 relative here).
    base = dataclasses.replace(base, config=base.config.replace(dtype="float64",
                                                                step_kernel="xla"))
    ev = Evaluator(load_default("front"), base, spec)
    u = to_unconstrained(np.array([[1.0, 1.0, 0.5]]))
    losses, _, states, err = ev(u, None, 0.3)
    assert not err.any() and np.isfinite(losses).all()
    return ev, u, states


def test_windowed_tangents_equal_central_differences_of_the_same_window(flow):
    """One window of 40 steps (4 frames): grad_P chi2 . dP/du from three jvp directions equals
    the central difference (h = 1e-6) of chi2 of the same window's profile, in every u."""
    ev, u, states = flow
    ad = WindowedTangents(ev, window_steps=40, snapshots=4)
    est = ad(u, states, windows=1)
    one = jax.tree_util.tree_map(lambda x: x[0], states)

    def chi2(x):
        profs, _, _ = ad.member(x, one, 1)
        return float(ev.misfit(profs[0]))

    h = 1e-6
    fd = np.array([(chi2(u[0] + h * e) - chi2(u[0] - h * e)) / (2 * h) for e in np.eye(3)])
    assert np.all(np.abs(fd) > 1e-5), fd  # each parameter moves this window's misfit
    np.testing.assert_allclose(est.grad[0], fd, rtol=1e-5)
    assert est.loss[0] == pytest.approx(chi2(u[0]), rel=1e-12)
    # the windows run on along the flow: a second window differs from the first
    two = ad(u, states, windows=2)
    assert not np.allclose(two.per_window[0, 0], two.per_window[0, 1])
    np.testing.assert_allclose(two.grad[0], two.per_window[0].mean(0), rtol=1e-12)


def test_pair_means_are_unbiased_with_honest_errors_on_a_quadratic_surrogate():
    """chi2(u) = (u - u*).H.(u - u*) / 2: members at u0 +- s eps_k (as the fit draws them) each
    return grad chi2 + noise (sd 0.5); the per-start mean estimates grad chi2(u0) (the
    smoothed gradient of a quadratic is the gradient itself) without bias, and its reported
    standard error matches the scatter of 400 repeats. Members taken one by one would report
    too large an error where the curvature is large: the pair's deviations +-s H eps_k cancel
    in the mean but not in the members' scatter. A pair with a failed member is left out."""
    h = np.array([[2.0, 0.6, 0.0], [0.6, 1.0, -0.3], [0.0, -0.3, 0.5]])
    u_star, u0, s = np.array([0.1, -0.4, 0.8]), np.array([0.5, 0.2, 0.0]), 0.3
    rng = np.random.default_rng(3)
    reps, stds, naive = [], [], []
    for _ in range(400):
        eps = rng.standard_normal((4, 3))
        us = np.concatenate([u0 + s * eps, u0 - s * eps])  # [8, 3]: one start's members
        per = (us - u_star) @ h + 0.5 * rng.standard_normal(us.shape)
        ok = np.ones(8, bool)
        ok[7] = False
        per[7] = 1e6  # a failed member: its pair (3) must not enter
        g, g_std = pair_mean_gradient(per[None], ok[None])
        reps.append(g[0])
        stds.append(g_std[0])
        naive.append(per[:7].std(0, ddof=1) / math.sqrt(7))
    reps, stds = np.array(reps), np.array(stds)
    exact = h @ (u0 - u_star)
    np.testing.assert_array_less(np.abs(reps.mean(0) - exact), 4 * reps.std(0) / math.sqrt(400))
    np.testing.assert_allclose(np.sqrt(np.mean(stds ** 2, 0)), reps.std(0), rtol=0.15)
    # along the stiffest direction (H_00 = 2) the members' own scatter over-reports by 1.6x
    assert np.sqrt(np.mean(np.array(naive)[:, 0] ** 2)) > 1.4 * reps.std(0)[0]
    g, g_std = pair_mean_gradient(np.ones((1, 4, 3)), np.array([[True, True, True, False]]))
    assert np.all(g == 1.0) and np.all(np.isnan(g_std))  # one good pair: no error estimate
    g, _ = pair_mean_gradient(np.ones((1, 2, 3)), np.array([[True, False]]))
    assert np.all(g == 0.0)  # no good pair: no step


def test_fit_with_the_ad_gradient_records_the_windowed_estimate(tmp_path):
    """One iteration of a one-start fit with ``gradient='ad'``: the recorded gradient is finite
    with a finite standard error, and differs from the antithetic estimate of the same members
    (so it is not the smoothing estimator relabelled); bad settings are refused."""
    base, spec = small_fit_settings()
    spec = dataclasses.replace(spec, starts=((1.0, 1.0, 0.5),), max_iter=1, pairs=2,
                               curvature_pairs=3, spinup=0.5, average=0.2, gradient="ad",
                               ad_window=0.004, ad_windows=2)
    ds = fit(load_default("front"), base, spec, out=tmp_path / "ad.nc")
    assert json.loads(ds.attrs["snowjax_fit"])["gradient"] == "ad"
    g, g_std = ds["grad"].values[0, 0], ds["grad_std"].values[0, 0]
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(g_std)) and np.all(g_std > 0)
    from inversion.fit import antithetic_gradient

    members, losses = ds["sample_u"].values[0], ds["sample_loss"].values[0]
    eps = (members[:2] - ds["u"].values[0, 0]) / spec.smoothing  # the plus members
    smooth = antithetic_gradient(losses[:2], losses[2:], eps, spec.smoothing)[0]
    assert not np.allclose(g, smooth)
    for bad, match in ((dict(gradient="fd"), "gradient must be one of"),
                       (dict(ad_windows=1), "ad_windows must be >= 2"),
                       (dict(ad_window=0.0), "ad_window must be > 0")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(spec, **bad)
    res = CliRunner().invoke(app, ["fit", "front", "--quick", "--out", str(tmp_path / "x.nc"),
                                   "--gradient", "fd", "--no-progress"])
    assert res.exit_code == 2 and "gradient must be one of" in res.output
