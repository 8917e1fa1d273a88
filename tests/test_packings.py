"""The packing term (inversion.packings): each packing's least-squares move of the best point
along the claimed directions, its covariance, and how the fit's claims carry it."""

import dataclasses
import math

import numpy as np
import pytest

from inversion.coordinates import to_unconstrained
from inversion.packings import check_packings, packing_shifts, residual_jacobian
from tests.test_fit import _fisher_ds


def test_the_residual_jacobian_is_the_slope_of_a_linear_profile():
    rng = np.random.default_rng(0)
    jac = rng.standard_normal((7, 3))  # d(r / sigma) / du
    sigma = rng.uniform(0.5, 2.0, 7)
    d = rng.standard_normal((9, 3)) * 0.25
    r = (1.3 + d @ jac.T) * sigma  # residuals in m/s
    r[4] = np.nan  # a failed member is left out
    np.testing.assert_allclose(residual_jacobian(d, r, sigma), jac, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="2 finite members for 4 coefficients"):
        residual_jacobian(d[3:6], r[3:6], sigma)


def test_a_packings_shift_is_the_move_that_refits_its_deviation():
    """Residuals linear in the claimed coordinates a: z(a) = z0 + A a. A packing whose flow
    deviates by delta from the packings' mean moves the least-squares minimum by exactly
    -(A^T A)^-1 A^T delta; a deviation the parameters cannot produce (orthogonal to A) moves
    nothing, and one they can (A b) moves it by -b."""
    rng = np.random.default_rng(1)
    k, f = 12, 3
    jac = rng.standard_normal((k, f))
    v, _ = np.linalg.qr(rng.standard_normal((f, f)))
    claimed = v[:, :2]  # two claimed directions in the free coordinates
    a = jac @ claimed
    sigma = np.full(k, 0.5)
    b = np.array([[0.3, -0.1], [-0.2, 0.4], [0.0, 0.0]])
    q, _ = np.linalg.qr(a, mode="complete")
    orth = q[:, 2:] @ rng.standard_normal((k - 2, 3))  # deviations A cannot produce
    z0 = rng.standard_normal(k)
    z = z0 + b @ a.T + orth.T  # [P, K] each packing's residual / sigma at u*
    shifts, cov = packing_shifts(jac @ claimed, z * sigma, sigma)
    # the minimiser of |z_p + A a|^2 for each packing, by the normal equations
    best = np.array([-np.linalg.solve(a.T @ a, a.T @ zp) for zp in z])
    np.testing.assert_allclose(shifts, best - best.mean(0), atol=1e-10)
    np.testing.assert_allclose(shifts, -(b - b.mean(0)), atol=1e-10)  # orth moves nothing
    np.testing.assert_allclose(cov, np.cov(best.T, ddof=1), atol=1e-12)
    with pytest.raises(ValueError, match="needs >= 2 packings"):
        packing_shifts(jac @ claimed, z[:1] * sigma, sigma)


def test_the_covariance_over_many_packings_is_the_spread_of_their_best_points():
    rng = np.random.default_rng(2)
    jac = rng.standard_normal((10, 2))
    spread = np.array([[0.04, 0.01], [0.01, 0.09]])  # of the packings' best points, in u
    b = rng.multivariate_normal(np.zeros(2), spread, size=4000)
    z = -b @ jac.T + 0.01 * rng.standard_normal((4000, 10))
    _, cov = packing_shifts(jac, z, np.ones(10))
    np.testing.assert_allclose(cov, spread, atol=0.006)


def test_the_small_sample_factor_gives_the_t_laws_two_sigma_coverage():
    """Draws of a new packing's move against a variance from 3 others: the 2-std interval of
    the widened variance holds 95.4 % of them, the raw one fewer."""
    from inversion.packings import small_sample_factor

    assert small_sample_factor(3) == pytest.approx(2.734, rel=1e-3)
    assert small_sample_factor(1000) == pytest.approx(1.0, abs=0.01)
    rng = np.random.default_rng(4)
    x = rng.standard_normal((200_000, 4))  # 3 known packings and a new one
    var = x[:, :3].var(axis=1, ddof=1)
    new = np.abs(x[:, 3] - x[:, :3].mean(1)) / np.sqrt(1.0 + 1.0 / 3.0)  # its own spread
    inside = np.mean(new <= 2.0 * np.sqrt(small_sample_factor(2) * var))
    assert inside == pytest.approx(0.9545, abs=0.003)
    assert np.mean(new <= 2.0 * np.sqrt(var)) < 0.85
    with pytest.raises(ValueError, match=">= 1 degree of freedom"):
        small_sample_factor(0)


def test_packing_seeds_are_checked():
    assert check_packings([1, np.int64(3)], seed=0) == (1, 3)
    for bad, match in (((1, 1), "distinct"), ((-1,), "integers >= 0"), ((1.5,), "integers"),
                       ((True,), "integers")):
        with pytest.raises(ValueError, match=match):
            check_packings(bad)
    with pytest.raises(ValueError, match="the fit's own packing seed 2"):
        check_packings((1, 2), seed=2)
    from inversion.fit import FitSpec

    assert FitSpec(packings=[2, 1]).packings == (2, 1)
    with pytest.raises(ValueError, match="distinct"):
        FitSpec(packings=(1, 1))


def test_the_claims_carry_the_packing_term():
    """A claimed direction's std is the data's and the packings' in quadrature; the posterior
    with the prior box and the per-direction words read the same covariance."""
    from inversion.directions import constrained_directions
    from inversion.uncertainty import partial_uncertainties, prior_variance

    theta = (2.0, 0.5, 0.4)
    c = np.array([0.0, 0.0, 1.0])  # mu_g claimed with w = 400, the eta's not
    ds = _fisher_ds(np.diag([0.0, -1.0, 400.0]), theta)
    ds["packing_covariance"] = (("parameter", "parameter_"), 0.03 ** 2 * np.outer(c, c))
    (d,) = constrained_directions(ds)
    assert d.std == pytest.approx(math.hypot(0.05, 0.03))
    got = partial_uncertainties(ds)
    prior = prior_variance((0.05, 1.0), (0.01, 100.0))
    sigma_mu = 1.0 / math.sqrt(1.0 / (0.05 ** 2 + 0.03 ** 2) + 1.0 / prior[2])
    assert got["u_posterior_std"][2] == pytest.approx(sigma_mu, rel=1e-10)
    # and without the term, the data's std alone
    ds = ds.drop_vars("packing_covariance")
    assert constrained_directions(ds)[0].std == pytest.approx(0.05)
    u = to_unconstrained(np.array(theta))
    assert np.isfinite(u).all()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    from inversion.fit import Evaluator
    from inversion.twin import synthetic_profile
    from snowjax.cli import small_fit_settings
    from snowjax.setup import build_column

    base, spec = small_fit_settings()
    spec = dataclasses.replace(spec, packings=(1,), spinup=1.0, average=0.3)
    column = build_column(base.config, base.seed)
    profile = synthetic_profile(base, (1.0, 1.0, 0.4), spec, column=column)
    return Evaluator(profile, base, spec, column=column), spec


def test_each_packing_runs_the_fits_protocol_on_its_own_column(small):
    from inversion.packings import packing_profiles

    ev, spec = small
    u = to_unconstrained(np.array([1.0, 1.0, 0.4]))
    loss, res, sigma, err = packing_profiles(ev, u, spec)
    assert loss.shape == (2,) and res.shape == (2, ev.n_data) and not err.any()
    # the fit's own packing: the same member as the fit's own evaluation of u from the cold
    # start; packing 1 is another column, so another flow
    own, _, _, _ = ev(u[None], None, spec.spinup)
    assert loss[0] == pytest.approx(float(own[0]), rel=1e-6)
    assert np.isfinite(res).all() and np.all(sigma > 0)
    assert not np.allclose(res[0], res[1])


def test_a_claims_response_is_its_slice_members_slope_over_its_two_sigma_range():
    """Along a claimed direction the residuals respond linearly within 2 stds of the claim
    and saturate beyond: the response is the slope of the members within the range (u* and
    each side), not the curvature batch's; a direction with too few members keeps the
    batch's."""
    from inversion.packings import mode_responses

    rng = np.random.default_rng(3)
    k = 6
    pattern = rng.standard_normal(k)
    jac = rng.standard_normal((k, 2)) * 10.0  # the curvature batch's (too steep)
    delta = np.array([0.0, -0.1, 0.1, -0.2, 0.2, -0.4, 0.4, -0.8, 0.8, 0.0, 0.3])
    mode = np.array([-1, 0, 0, 0, 0, 0, 0, 0, 0, -1, 1])
    z = np.clip(delta, -0.4, 0.4)[:, None] * pattern  # linear to 0.4, flat beyond
    resp, source = mode_responses(jac, np.eye(2), [0.2, 0.2], (mode, delta, z))
    np.testing.assert_allclose(resp[:, 0], pattern, atol=1e-12)  # the +-0.8 members left out
    np.testing.assert_allclose(resp[:, 1], jac[:, 1])  # one member of its own: the batch's
    assert source == ["8 slice members", "curvature batch"]  # 2 u*, 6 within 0.4


def test_the_packing_term_moves_a_claim_by_its_packings_spread(small):
    """End to end on the CI column: a claim along logit mu_g gets the covariance of the two
    packings' moves, each the deviation's projection on the measured response."""
    from inversion.packings import packing_term

    ev, spec = small
    u = to_unconstrained(np.array([1.0, 1.0, 0.4]))
    d = np.concatenate([np.zeros((1, 3)), 0.3 * np.eye(3), -0.3 * np.eye(3)])
    _, profiles, _, err = ev(u + d, None, spec.spinup)
    assert not err.any()
    logs = []
    c, record = packing_term(ev, spec, u, d, profiles, np.eye(3), np.array([False, False, True]),
                             np.array([0.0, 0.0, 100.0]), log=logs.append)
    assert record["status"] == "applied: 2 packings" and "mode 2: std 0.1 ->" in logs[0]
    shift = record["shift"][:, 2]
    assert np.all(np.isfinite(shift)) and shift.sum() == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(record["shift"][:, :2]).all()  # unclaimed modes do not move
    # twice the sample variance of two moves (P - 1 = 1), times the t law's factor for 1 dof
    assert record["factor"] == pytest.approx(48.77, rel=1e-3)
    assert c[2, 2] == pytest.approx(2.0 * record["factor"] * 2.0 * shift[0] ** 2)
    assert c[2, 2] > 0
    assert np.count_nonzero(c) == 1


TWO_LANES = """
import dataclasses, json
import jax
import numpy as np
from inversion.coordinates import to_unconstrained
from inversion.fit import Evaluator
from inversion.packings import packing_profiles
from inversion.profiles import load_default
from snowjax.cli import small_fit_settings
from snowjax.engine import BatchEngine
from snowjax.setup import build_column

base, spec = small_fit_settings()
spec = dataclasses.replace(spec, packings=(1,), spinup=1.0, average=0.3)
col = build_column(base.config, base.seed)
placed = {}

class Placed(Evaluator):  # records the devices each packing's final states live on
    def __call__(self, u, states=None, transient=1.0, progress=None):
        out = super().__call__(u, states, transient, progress)
        placed[int(self.base.seed)] = sorted(d.id for d in out[2].position.devices())
        return out

ev = Placed(load_default("front"), base, spec, column=col)
u = to_unconstrained(np.array([1.0, 1.0, 0.4]))
two, r_two, _, _ = packing_profiles(ev, u, spec)
lanes = dict(placed)
ev.engine = BatchEngine(col, base, devices=jax.devices()[:1])
one, r_one, _, _ = packing_profiles(ev, u, spec)
print(json.dumps({"devices": [d.id for d in jax.devices()], "lanes": lanes, "alone": placed,
                  "two": two.tolist(), "one": one.tolist(),
                  "r_two": r_two.tolist(), "r_one": r_one.tolist()}))
"""


def test_two_devices_run_the_packings_side_by_side_each_on_its_own_device():
    """On two devices the packing term runs one thread per device, the fit's packing on the
    first and packing 1 on the second, each engine's arrays on its own device; the numbers
    are those of both packings run one after the other on one device."""
    from tests.helpers import two_device_json

    r = two_device_json(TWO_LANES)
    assert r["devices"] == [0, 1]
    assert r["lanes"] == {"0": [0], "1": [1]}
    assert r["alone"] == {"0": [0], "1": [0]}
    assert np.all(np.isfinite(r["two"])) and np.ptp(r["two"]) > 0  # two different flows
    np.testing.assert_array_equal(r["two"], r["one"])
    np.testing.assert_array_equal(r["r_two"], r["r_one"])
