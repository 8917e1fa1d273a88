"""The direction slices (inversion.slices) and the starting scan (inversion.scan)."""

import math

import numpy as np
import pytest

from inversion.fit import FitSpec
from inversion.scan import CORNERS, best_points, scan_design
from inversion.slices import (
    FAR_OFFSETS,
    SLICE_OFFSETS,
    open_sides,
    side_end,
    side_ends,
    side_reach,
    slice_members,
    sliced_eigenvalues,
)


def _slice(w, rise_of, v=None, u=(0.0, 0.0, 0.0), eta_bounds=None):
    """Slice members of eigenvalues ``w`` and the widened eigenvalues for the rise ``rise_of``
    (a function of the mode and the offset) measured on them."""
    v = np.eye(3)[:, : len(w)] if v is None else np.asarray(v, float)
    members, mode, delta = slice_members(np.asarray(u, float), v, np.asarray(w, float),
                                         eta_bounds=eta_bounds)
    rise = np.array([0.0 if m < 0 else rise_of(m, d) for m, d in zip(mode, delta, strict=True)])
    return members, mode, delta, *sliced_eigenvalues(w, mode, delta, rise)


def test_a_gaussian_likelihood_keeps_its_fisher_width():
    """-2 ln L = w delta^2 exactly: the slice's 2-sigma ends are at 2 / sqrt(w), so every
    eigenvalue stays what it was."""
    w = np.array([4.0, 0.25, 9.0])
    *_, w_new, width, ends = _slice(w, lambda m, d: w[m] * d * d)
    np.testing.assert_allclose(w_new, w, rtol=1e-12)
    np.testing.assert_allclose(width, 1.0 / np.sqrt(w), rtol=1e-12)
    np.testing.assert_allclose(ends, 2.0 / np.sqrt(w)[:, None] * np.ones((1, 2)), rtol=1e-12)
    # and the 68 % ends (-2 ln L up by 1) at one std, between the points at 1 and 2 stds' offsets
    members, mode, delta, *_ = _slice(w, lambda m, d: w[m] * d * d)
    rise = np.array([0.0 if m < 0 else w[m] * d * d for m, d in zip(mode, delta, strict=True)])
    np.testing.assert_allclose(side_ends(mode, delta, rise, 3, level=1.0),
                               1.0 / np.sqrt(w)[:, None] * np.ones((1, 2)), rtol=1e-12)


def test_a_flat_valley_with_steep_walls_is_widened_to_its_likelihood_ratio_interval():
    """A misfit flat within |delta| < a and quadratic outside (w_out (|delta| - a)^2): the
    Fisher bowl fitted at u* says std 1 / sqrt(w); the slice's -2 ln L first reaches 4 between
    its points at 2 and 4 of those stds, where linear interpolation puts it."""
    w, a, w_out = 4.0, 1.5, 100.0  # Fisher std 0.5: the points at 0.5, 1 and 2
    rise = lambda m, d: w_out * max(abs(d) - a, 0.0) ** 2  # noqa: E731
    *_, w_new, width, ends = _slice([w], rise)
    assert rise(0, 1.0) == 0.0 and rise(0, 2.0) == pytest.approx(25.0)
    end = 1.0 + 1.0 * 4.0 / 25.0  # the 2-sigma end, past the Fisher one (1.0)
    assert width[0] == pytest.approx(end / 2.0, rel=1e-12)
    assert w_new[0] == pytest.approx(1.0 / (end / 2.0) ** 2, rel=1e-12) and w_new[0] < w


def test_a_slice_never_narrows_a_claim_and_a_flat_one_drops_it():
    w = np.array([1.0, 1.0])
    # mode 0 twice as steep as claimed: kept at w; mode 1 no rise at all: unconstrained
    *_, w_new, width, ends = _slice(w, lambda m, d: (4.0 * d * d) if m == 0 else 0.0)
    assert w_new[0] == w[0] and width[0] == pytest.approx(0.5)
    assert w_new[1] == 0.0 and math.isinf(width[1]) and np.isinf(ends[1]).all()


def test_the_larger_side_sets_the_width_and_a_rise_short_of_the_level_is_extrapolated():
    # the + side quadratic with std 1 (rise 4 at 2), the - side rising 1 at 4: its quadratic
    # through that point reaches 4 at 8, so the std is 4
    *_, w_new, width, ends = _slice([1.0], lambda m, d: d * d if d > 0
                                    else (0.0 if d > -4 else 1.0))
    assert width[0] == pytest.approx(4.0)
    assert w_new[0] == pytest.approx(1.0 / 16.0)
    np.testing.assert_allclose(ends[0], [8.0, 2.0])  # one-sided: the file keeps both ends


def test_side_end_interpolates_extrapolates_and_skips_failed_points():
    assert side_end([1.0, 2.0], [1.0, 4.0]) == pytest.approx(2.0)
    assert side_end([-1.0, -2.0, -4.0], [2.0, 6.0, 30.0]) == pytest.approx(1.5)
    assert side_end([1.0, 2.0], [0.25, 1.0]) == pytest.approx(4.0)  # 2 sqrt(4 / 1)
    assert side_end([1.0, 2.0], [1.0, np.nan]) == pytest.approx(2.0)  # 1 sqrt(4 / 1)
    assert math.isinf(side_end([1.0, 2.0], [-0.5, 0.0]))
    assert math.isinf(side_end([], []))


def test_slice_members_lie_along_each_claimed_mode_in_fisher_stds_inside_the_box():
    u = np.array([math.log(50.0), 0.0, 0.2])
    v = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    w = np.array([0.25, np.nan])  # mode 0: std 2; mode 1 not claimed
    members, mode, delta = slice_members(u, v, w, eta_bounds=(0.01, 100.0))
    assert mode[0] == -1 and delta[0] == 0.0 and np.array_equal(members[0], u)
    assert set(mode[1:]) == {0}
    np.testing.assert_allclose(members[1:] - u, delta[1:, None] * v[:, 0], atol=1e-12)
    # the - side reaches 2, 4 and 8 in ln eta_a; the + side stops at the box (ln 2 = 0.69),
    # once: the cut points it would repeat are left out
    minus = np.sort(-delta[delta < 0])
    np.testing.assert_allclose(minus, 2.0 * np.array(SLICE_OFFSETS))
    np.testing.assert_allclose(delta[delta > 0], [math.log(2.0)], rtol=1e-12)
    assert np.all(members[:, 0] <= math.log(100.0) + 1e-12)
    assert len(mode) == 1 + len(SLICE_OFFSETS) + 1


def test_a_side_that_does_not_rise_is_sliced_further_out_and_only_that_side():
    """The first batch's - side reaches R = 4 and its + side does not: only (mode 0, +) gets the
    far batch, at 8 and 16 Fisher stds, and its end is then read between measured points."""
    w = np.array([1.0])
    v = np.eye(3)[:, :1]
    _, mode, delta = slice_members(np.zeros(3), v, w)
    rise = np.where(delta < 0, delta * delta, 0.05 * delta * delta)  # + side: 0.8 at 4
    assert open_sides(mode, delta, rise) == {(0, 1.0)}
    _, f_mode, f_delta = slice_members(np.zeros(3), v, w, offsets=FAR_OFFSETS,
                                       sides={(0, 1.0)})
    assert f_mode[0] == -1 and np.all(f_delta[1:] > 0)
    np.testing.assert_allclose(f_delta[1:], FAR_OFFSETS)
    all_delta = np.concatenate([delta, f_delta])
    all_rise = np.concatenate([rise, 0.05 * f_delta ** 2])  # 3.2 at 8, 12.8 at 16
    _, width, ends = sliced_eigenvalues(w, np.concatenate([mode, f_mode]), all_delta, all_rise)
    assert ends[0, 0] == pytest.approx(2.0)
    assert ends[0, 1] == pytest.approx(8.0 + 8.0 * (4.0 - 3.2) / (12.8 - 3.2))


def test_the_far_batch_makes_only_points_beyond_what_the_first_batch_reached():
    """The + side reaches the box's edge (ln eta_a = ln 100) already at 2 Fisher stds: a far
    batch there would only repeat that edge, so it gets none. The - side has room: its far
    members lie beyond its reach of 8, at 16 and at the box's other edge. A side whose reach
    is already the box's edge gets nothing."""
    box = (1e-8, 100.0)
    u = np.array([math.log(100.0) - 3.0, 0.0, 0.0])
    v, w = np.eye(3)[:, :1], np.array([0.25])  # Fisher std 2: the + side's 4 and 8 clip to 3
    _, mode, delta = slice_members(u, v, w, eta_bounds=box)
    reach = side_reach(mode, delta, 1)
    np.testing.assert_allclose(reach, [[8.0, 3.0]])
    _, f_mode, f_delta = slice_members(u, v, w, eta_bounds=box, offsets=FAR_OFFSETS,
                                       sides={(0, 1.0), (0, -1.0)}, beyond=reach)
    assert f_mode[0] == -1 and f_delta[0] == 0.0
    to_edge = u[0] - math.log(box[0])  # 20.0: 32 clips to it
    np.testing.assert_allclose(f_delta[1:], [-16.0, -to_edge])
    _, f_mode, _ = slice_members(u, v, w, eta_bounds=box, offsets=FAR_OFFSETS,
                                 sides={(0, -1.0), (0, 1.0)}, beyond=np.array([[to_edge, 3.0]]))
    assert f_mode.tolist() == [-1]


def test_scan_designs_parse_and_bad_ones_say_what_is_allowed():
    assert scan_design("corners") == CORNERS and len(CORNERS) == 8
    assert scan_design(" 0.3,0.3,0.55; 3,3,0.35 ") == ((0.3, 0.3, 0.55), (3.0, 3.0, 0.35))
    with pytest.raises(ValueError, match="a point is 'eta_a,eta_f,mu_g'.*corners"):
        scan_design("0.3,0.3")
    with pytest.raises(ValueError, match="no points"):
        scan_design(" ; ")
    np.testing.assert_array_equal(best_points([3.0, np.nan, 1.0, 2.0], 2), [2, 3])
    with pytest.raises(ValueError, match="only 1 of 3 points ran"):
        best_points([np.nan, 1.0, np.nan], 2)


@pytest.mark.parametrize("bad, match", [
    (dict(scan=((1.0, 1.0, 0.5),)), "cannot choose 3 starts"),
    (dict(scan=((1.0, 1.0, 0.5),) * 2 + ((1.0, 1.0, 1.5),)), "scan point mu_g 1.5"),
    (dict(scan=((1.0, 1.0, 0.5),) * 2 + ((1.0, 500.0, 0.5),)), "scan point eta_a, eta_f"),
    (dict(scan=((1.0, 1.0),) * 3), "a scan point is"),
])
def test_fit_spec_rejects_a_bad_scan(bad, match):
    with pytest.raises(ValueError, match=match):
        FitSpec(**bad)


def test_slice_bounds_state_the_finite_ends_of_unconstrained_directions_in_words():
    """A mode the slice left unconstrained (eigenvalue 0) with one finite 2-sigma end is a
    one-sided bound; its orientation is the reported one (largest coefficient positive), so a
    slice along -c bounds c from the other side. A mode still claimed is not a bound, and
    neither is an end extrapolated past the side's farthest member."""
    import json

    import xarray as xr

    from inversion.directions import slice_bounds

    v = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])  # mode 0 along -logit
    ds = xr.Dataset({
        "fisher_eigenvalues": (("mode",), [0.0, 0.0, 2.0]),
        "fisher_eigenvectors": (("parameter", "mode"), v),
        "slice_end": (("mode", "side"), [[0.5, np.inf], [np.inf, np.inf], [0.3, 0.3]]),
        # the members: u*, mode 0 at -0.25, -1 and +1, mode 2 at -+0.4
        "slice_mode": (("slice_member",), [-1, 0, 0, 0, 2, 2]),
        "slice_offset": (("slice_member",), [0.0, -0.25, -1.0, 1.0, -0.4, 0.4]),
        "eta_a": 1.0, "eta_f": 1.0, "mu_g": 0.525,  # u* = (0, 0, 0)
    }, attrs={"snowjax_fit": json.dumps({"mu_bounds": [0.05, 1.0]}), "misfit_matches_data": 1})
    bounds = slice_bounds(ds)
    assert len(bounds) == 1  # mode 1 has no finite end, mode 2 is claimed
    b = bounds[0]
    np.testing.assert_allclose(b.coefficients, [0.0, 0.0, 1.0])
    # the slice's - side along -logit is the + side of logit: logit mu_g < 0.5
    assert b.lo == -math.inf and b.hi == pytest.approx(0.5)
    assert b.words() == "1.00 logit mu_g < 0.5"
    assert b.holds([0.0, 0.0, 0.4]) and not b.holds([0.0, 0.0, 0.6])
    # the same end when the side's members reach only 0.25 (quadratic extrapolation): no bound
    ds["slice_offset"] = ("slice_member", [0.0, -0.25, -0.1, 1.0, -0.4, 0.4])
    assert slice_bounds(ds) == []
    assert ds["slice_end"].values[0, 0] == 0.5  # the file's end itself is kept
    ds["slice_offset"] = ("slice_member", [0.0, -0.25, -1.0, 1.0, -0.4, 0.4])
    # the packings' spread along the mode (variance 0.06 in u) widens the end in quadrature:
    # sqrt(0.5^2 + 4 0.06) = 0.7
    ds["packing_mode_variance"] = ("mode", [0.06, 0.0, 0.0])
    assert slice_bounds(ds)[0].hi == pytest.approx(0.7)
    ds = ds.drop_vars("packing_mode_variance")
    ds.attrs["misfit_matches_data"] = 0
    assert slice_bounds(ds) == []


def test_the_fit_logs_a_slice_member_that_beats_u_star_and_one_that_failed():
    """finish's slice stage on a known misfit: chi2 = 0.5 + (c . (u - u0))^2 / 2 along the
    claimed direction c = e_mu, with its minimum u0 one u above u*: the + side's members fit
    better than u* (a rise below -1), which the log must say, and the member whose simulation
    failed (error code 1) is named and left out, not counted as a rise."""
    from inversion.finish import _slice
    from snowjax.state import describe_error

    u_star, k_eff = np.zeros(3), 4.0
    spec = FitSpec(starts=((1.0, 1.0, 0.5),))

    def evaluate(members):
        d = members[:, 2] - 1.0
        loss = 0.5 + 0.5 * d * d
        err = np.zeros(len(members), int)
        err[-1] = 1  # the batch's last member failed
        return np.where(err, np.nan, loss), [None] * len(loss), None, err

    lines = []
    v = np.eye(3)
    w = np.array([np.nan, np.nan, 4.0])  # mode 2 claimed, Fisher std 0.5
    w_new, rec = _slice(evaluate, u_star, v, w, np.array([False, False, True]), k_eff, spec,
                        lines.append)
    text = "\n".join(lines)
    assert "fits better than u*" in text and "along mode 2" in text
    # the best member: +1 u (2 Fisher stds) where chi2 = 0.5 against u*'s 1.0: rise -2
    assert rec["lowest"] == pytest.approx(k_eff * (0.5 - 1.0))
    assert "slice member(s) failed" in text and describe_error(1) in text
    assert np.isnan(rec["rise"][rec["loss"] != rec["loss"]]).all()
    assert w_new[2] <= 4.0  # a slice only widens


def test_side_reach_is_each_side_s_farthest_member():
    """The reach that separates a measured end from an extrapolated one: the largest |delta|
    per (mode, side), 0 where a side has no member, u* (mode -1) ignored."""
    reach = side_reach([-1, 0, 0, 0, 2, -1, 2], [0.0, -1.0, 1.0, 2.5, 0.4, 0.0, 0.8], 3)
    np.testing.assert_array_equal(reach, [[1.0, 2.5], [0.0, 0.0], [0.0, 0.8]])
