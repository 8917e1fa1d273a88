"""The initial column: polydisperse disks grown and relaxed over a fixed ground row."""


import numpy as np
import pytest

from snowjax.packing import PackedColumn, pack_column

R_MIN, R_MAX, R_G = 0.032, 0.048, 0.04
PHI = 0.85
SMALL = dict(
    length=0.8, height=0.6, r_min=R_MIN, r_max=R_MAX, volume_fraction=PHI, ground_radius=R_G
)
Y_TOP = SMALL["height"] + 0.25 * np.pi * R_G  # packing ceiling: the column's area is L * H
# Regression baselines, not derived bounds: the overlap the packer leaves depends on its
# relaxation schedule (growth stages, anneal, polish), not on a physical law, so these
# thresholds are measured values with a margin and guard against the packer getting worse.
# Where they come from: commit 179c042 ("Initial packing by growth and relaxation", 2-core
# x86, jax 0.10.1): a small column is dominated by its two boundary layers (bumpy ground, flat
# ceiling), which pack looser than the bulk, so its bulk is squeezed harder than at full size:
# 3.9-6.2 % of r_min over seeds 0-7 at 0.8 m x 0.6 m (seeds 0 and 2, used below: 4.6 and 4.5 %
# on 2026-12-17), against 1.67-1.93 % at full size (seeds 0-3; snowjax.packing's docstring).
# Each threshold is the worst measured value plus 13-30 %.
SMALL_OVERLAP_TOL = 0.07  # fraction of r_min; regression baseline 0.062 (seeds 0-7)
FULL_OVERLAP_TOL = 0.025  # regression baseline 0.0193 (seeds 0-3)


def _small(seed=0, **kw):
    return pack_column(**{**SMALL, **kw}, seed=seed, dtype=np.float64)


@pytest.fixture(scope="module")
def column() -> PackedColumn:
    return _small(seed=0)


def _as_np(col):
    return (
        np.asarray(col.positions),
        np.asarray(col.radii),
        np.asarray(col.ground_positions),
        np.asarray(col.ground_radii),
    )


def _all_overlaps(col, length):
    """Every pairwise overlap r_i + r_j - d_ij [m] (flowing-flowing and flowing-ground), by
    brute force with the periodic minimum image in x; independent of the packer's pair list."""
    pos, rad, gpos, grad_ = _as_np(col)
    n = pos.shape[0]
    p = np.concatenate([pos, gpos])
    r = np.concatenate([rad, grad_])
    d = p[:n, None, :] - p[None, :, :]
    d[..., 0] -= length * np.round(d[..., 0] / length)
    dist = np.hypot(d[..., 0], d[..., 1])
    ov = r[:n, None] + r[None, :] - dist
    ov[np.arange(n), np.arange(n)] = -np.inf  # no self-overlap
    return ov  # [n, n + g]


def _disk_mask(xs, ys, pos, rad, length):
    """[ys, xs] points inside any of the disks (periodic in x)."""
    inside = np.zeros((ys.size, xs.size), dtype=bool)
    for (cx, cy), r in zip(pos, rad, strict=True):
        iy = np.nonzero(np.abs(ys - cy) <= r)[0]
        dx = xs[None, :] - cx
        dx -= length * np.round(dx / length)
        inside[iy] |= dx**2 + (ys[iy, None] - cy) ** 2 <= r**2
    return inside


def _covered_fraction(col, length, y_top, spacing=4e-4):
    """By rasterising: area of the flowing disks in the space between the ground row's surface
    and the ceiling y_top, over the area of that space."""
    pos, rad, gpos, grad_ = _as_np(col)
    xs = np.arange(spacing / 2, length, spacing)
    ys = np.arange(spacing / 2, y_top, spacing)
    space = ~_disk_mask(xs, ys, gpos, grad_, length)
    flowing = _disk_mask(xs, ys, pos, rad, length)
    return (flowing & space).sum() / space.sum(), space.sum() * spacing**2


def test_same_seed_gives_identical_arrays(column):
    again = _small(seed=0)
    for a, b in zip(_as_np(column), _as_np(again), strict=True):
        np.testing.assert_array_equal(a, b)
    assert again.achieved_volume_fraction == column.achieved_volume_fraction
    assert again.max_overlap == column.max_overlap


def test_other_seed_gives_other_packing(column):
    other = _small(seed=2)  # seed 2 once made an unguarded polish step diverge
    pos, rad = np.asarray(other.positions), np.asarray(other.radii)
    ref_pos, ref_rad = np.asarray(column.positions), np.asarray(column.radii)
    assert pos.shape != ref_pos.shape or not np.allclose(pos, ref_pos)
    assert rad.shape != ref_rad.shape or not np.allclose(rad, ref_rad)
    assert np.all(np.isfinite(pos)) and np.all(pos[:, 1] > 0) and np.all(pos[:, 1] < Y_TOP)
    assert abs(other.achieved_volume_fraction - PHI) < 0.01
    assert other.max_overlap < SMALL_OVERLAP_TOL


def test_volume_fraction_reaches_the_target(column):
    length, height = SMALL["length"], SMALL["height"]
    assert abs(column.achieved_volume_fraction - PHI) < 0.01
    # The reported fraction is the covered share of the space between ground row and ceiling,
    # and that space has the column's area L * H.
    raster, space = _covered_fraction(column, length, Y_TOP)
    assert space == pytest.approx(length * height, rel=2e-3)
    assert abs(raster - column.achieved_volume_fraction) < 1e-3
    # Total disk area is what was asked for (N chosen by area).
    area = np.sum(np.pi * np.asarray(column.radii) ** 2)
    assert abs(area / (length * height) - PHI) < 0.5 * np.pi * R_MAX**2 / (length * height)


def test_disks_sit_above_the_ground_inside_the_period(column):
    length = SMALL["length"]
    pos, rad, gpos, grad_ = _as_np(column)
    assert np.all((pos[:, 0] >= 0.0) & (pos[:, 0] < length))
    n = pos.shape[0]
    ground_overlap = _all_overlaps(column, length)[:, n:]
    assert ground_overlap.max() < SMALL_OVERLAP_TOL * R_MIN
    # No disk below the ground row: every centre is higher than a ground-disk centre plus the
    # clearance of a disk wedged in a hollow between two touching ground disks.
    wedged = np.sqrt((rad + R_G) ** 2 - R_G**2)
    assert np.all(pos[:, 1] > 0.98 * wedged)
    # ... and none sticks out through the packing ceiling by more than the overlap tolerance.
    assert np.all(pos[:, 1] + rad <= Y_TOP + SMALL_OVERLAP_TOL * R_MIN)


def test_max_overlap_is_reported_honestly_and_small(column):
    worst = _all_overlaps(column, SMALL["length"]).max()
    assert column.max_overlap == pytest.approx(max(worst, 0.0) / R_MIN, rel=1e-9, abs=1e-12)
    assert column.max_overlap < SMALL_OVERLAP_TOL


def test_radii_are_uniform_in_range(column):
    rad = np.asarray(column.radii)
    assert np.all((rad >= R_MIN) & (rad <= R_MAX))
    sigma_mean = (R_MAX - R_MIN) / np.sqrt(12 * rad.size)
    assert abs(rad.mean() - 0.5 * (R_MIN + R_MAX)) < 4 * sigma_mean


def test_ground_row_touches_and_spans_the_period_exactly(column):
    length = SMALL["length"]
    _, _, gpos, grad_ = _as_np(column)
    g = round(length / (2 * R_G))
    assert gpos.shape == (g, 2) and grad_.shape == (g,)
    np.testing.assert_array_equal(grad_, R_G)
    np.testing.assert_array_equal(gpos[:, 1], 0.0)
    np.testing.assert_allclose(gpos[:, 0], (np.arange(g) + 0.5) * 2 * R_G, rtol=0, atol=1e-15)
    gaps = np.diff(np.concatenate([gpos[:, 0], gpos[:1, 0] + length]))  # includes the wrap
    np.testing.assert_allclose(gaps, 2 * R_G, rtol=0, atol=1e-12)


def test_given_particle_count_and_output_dtype():
    col = pack_column(40, **SMALL, seed=3)  # default dtype float32
    assert col.positions.shape == (40, 2) and col.radii.shape == (40,)
    assert col.positions.dtype == np.float32 and col.ground_positions.dtype == np.float32
    x = np.asarray(col.positions)[:, 0]
    assert np.all((x >= 0) & (x < SMALL["length"]))
    # 40 disks fill well under jamming: the relaxation removes every overlap.
    assert col.max_overlap < 1e-6
    area = np.sum(np.pi * np.asarray(col.radii, float) ** 2) / (0.8 * 0.6)
    assert col.achieved_volume_fraction <= area + 1e-6


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(r_min=0.0), "r_min"),
        (dict(r_min=-0.01), "r_min"),
        (dict(r_max=0.03), "r_max"),  # below r_min = 0.032
        (dict(volume_fraction=0.0), "volume_fraction"),
        (dict(volume_fraction=0.95), "volume_fraction"),
        (dict(volume_fraction=-0.5), "volume_fraction"),
        (dict(length=0.0), "length"),
        (dict(length=-0.8), "length"),
        (dict(length=0.81), "multiple"),  # not a whole number of ground disks
        (dict(height=0.0), "height"),
        (dict(height=-1.0), "height"),
        (dict(n_particles=0), "n_particles"),
        (dict(n_particles=-3), "n_particles"),
        (dict(n_particles=2.5), "n_particles"),
        (dict(n_particles=1000), "n_particles"),  # cannot fit in 0.8 m x 0.6 m
        (dict(ground_radius=0.0), "ground_radius"),
        (dict(ground_radius=-0.04), "ground_radius"),
        (dict(seed=-1), "seed"),
        (dict(anneal_steps=-1), "anneal_steps"),
    ],
)
def test_bad_input_raises_naming_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name):
        pack_column(**{**SMALL, "n_particles": None, "seed": 0, **kwargs})


@pytest.mark.slow
def test_full_size_column():
    # its cost is a benchmark's figure (sweep_speed.py's pack_s), not a test's
    col = pack_column(seed=0, dtype=np.float64)  # 3.2 m x 2.5 m at phi = 0.85
    n = col.radii.shape[0]
    assert 1300 <= n <= 1370
    assert abs(col.achieved_volume_fraction - PHI) < 0.01
    assert col.max_overlap < FULL_OVERLAP_TOL
    worst = _all_overlaps(col, 3.2).max()
    assert col.max_overlap == pytest.approx(worst / R_MIN, rel=1e-9)
    assert col.ground_positions.shape == (40, 2)
