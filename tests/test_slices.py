"""The direction slices (inversion.slices) and the starting scan (inversion.scan)."""

import math

import numpy as np
import pytest

from inversion.fit import FitSpec
from inversion.scan import CORNERS, best_points, scan_design
from inversion.slices import SLICE_OFFSETS, side_end, slice_members, sliced_eigenvalues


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
    assert set(mode[1:]) == {0} and len(mode) == 1 + 2 * len(SLICE_OFFSETS)
    np.testing.assert_allclose(members[1:] - u, delta[1:, None] * v[:, 0], atol=1e-12)
    # the - side reaches 2, 4 and 8 in ln eta_a; the + side stops at the box (ln 2 = 0.69)
    minus = np.sort(-delta[delta < 0])
    np.testing.assert_allclose(minus, 2.0 * np.array(SLICE_OFFSETS))
    np.testing.assert_allclose(delta[delta > 0], math.log(2.0), rtol=1e-12)
    assert np.all(members[:, 0] <= math.log(100.0) + 1e-12)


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
