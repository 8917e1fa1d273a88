"""The readings x scenarios score (snowjax.readings): agreement, shape mismatches, the seed
spread test, and every named reading is a valid ``--set`` list."""

import csv
import math

import pytest

from snowjax.catalogue import FULL, with_reading
from snowjax.readings import (
    LOOP_READINGS,
    READINGS,
    TOLERANCE,
    parse_settings,
    score_readings,
    score_row,
)


def _row(slip, surface, shape_match="yes", spread=("", ""), paper=(7.0, 33.0)):
    return {"row": "scenario_1", "shape_match": shape_match, "n_seeds": "3",
            "slip_velocity_paper": paper[0], "slip_velocity_snowjax": slip,
            "slip_velocity_snowjax_spread": spread[0],
            "surface_velocity_paper": paper[1], "surface_velocity_snowjax": surface,
            "surface_velocity_snowjax_spread": spread[1],
            "shape_paper": "Bagnold", "shape_snowjax": "Bagnold"}


def test_a_scenario_agrees_only_with_its_shape_and_both_velocities_within_tolerance():
    assert score_row(_row(6.91, 34.1))["agrees"]
    edge = 7.0 * (1 + TOLERANCE)
    assert score_row(_row(edge * 0.999, 33.0))["agrees"]
    assert not score_row(_row(edge * 1.001, 33.0))["agrees"]
    assert not score_row(_row(7.0, 33.0 * (1 - TOLERANCE) * 0.99))["agrees"]
    s = score_row(_row(7.0, 33.0, shape_match="no"))
    assert s["shape_mismatch"] and not s["agrees"]


def test_the_log_error_is_the_mean_absolute_log_ratio():
    s = score_row(_row(14.0, 33.0 / 2.0))
    assert s["log_error"] == pytest.approx(math.log(2.0))
    assert score_row(_row(0.0, 33.0))["log_error"] == math.inf  # a stopped flow is not close


def test_a_row_without_paper_velocities_never_agrees():
    s = score_row(_row(7.0, 33.0, paper=("", "")))
    assert not s["agrees"] and math.isnan(s["log_error"])


def test_within_spread_means_within_two_seed_standard_deviations():
    s = score_row(_row(9.0, 33.5, spread=(1.01, "")))  # slip 2 off with std 1.01
    assert s["slip_velocity_within_spread"]
    assert not s["surface_velocity_within_spread"]  # no spread: never "within"
    assert not score_row(_row(9.0, 33.0, spread=(0.99, 1.0)))["slip_velocity_within_spread"]


def test_a_stopped_flow_is_not_moving_whatever_its_round_off_velocity():
    """A seed mean of 5e-6 m/s (a stopped column's jitter) is a stopped flow, as the shape
    classifier says below V_STOPPED: it scores inf (left out of the mean as not moving), not a
    finite |ln(5e-6 / 6)| = 14 that would swamp the mean (reading c025, 2026-12-22)."""
    s = score_row(_row(5e-6, 8e-6, paper=(6.0, 12.5)))
    assert s["log_error"] == math.inf and not s["agrees"]
    assert score_row(_row(0.2, 0.5, paper=(6.0, 12.5)))["log_error"] < math.inf


@pytest.mark.parametrize("name", sorted(READINGS))
def test_every_named_reading_is_a_valid_setting(name):
    cfg, par = parse_settings(list(READINGS[name]))
    mode = with_reading(FULL, cfg, par)
    assert (mode == FULL) == (name == "baseline")


def test_score_readings_writes_a_readings_table(tmp_path):
    cols = list(_row(1, 1))
    for name, rows in {"baseline": [_row(6.9, 34.0), _row(7.0, 50.0) | {"row": "scenario_2"}],
                       "c0": [_row(1.0, 2.0, shape_match="no")],
                       "b": [_row(5.2, 26.0, paper=(5.0, 25.0)) | {"row": "scenario_2"}]}.items():
        (tmp_path / name).mkdir()
        with open(tmp_path / name / "table.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=cols)
            w.writeheader()
            w.writerows(rows)
    scores = score_readings(tmp_path, ["baseline", "c0", "a", "b"])  # "a" has no table
    assert scores["baseline"]["agree"] == 1 and scores["baseline"]["scenarios"] == 2
    assert scores["c0"] == dict(agree=0, shape_mismatches=1, scenarios=1, not_moving=0,
                                baseline_agree_same_rows=1,
                                log_error=round((math.log(7.0) + math.log(16.5)) / 2, 3))
    assert "a" not in scores
    md = (tmp_path / "readings.md").read_text()
    assert "| baseline (defaults) |" in md and "| c0 (bond_moment_factor=0) |" in md
    # a loop reading (its own study wrote its table) is scored alike, under its description,
    # and a scenario it brings within tolerance is reproduced under it
    assert scores["b"]["agree"] == 1 and f"| b ({LOOP_READINGS['b']}) |" in md
    assert "- scenario_2: reproduced under reading b" in md


def _bonds_dataset(fb_n, m_b, bonded, factor=1.0):
    import numpy as np
    import xarray as xr

    k = len(fb_n)
    pairs = np.array([[0] * k + [4], [1] * k + [4]])  # the last slot is empty (index N)
    pad = lambda a: np.append(np.asarray(a, float), 0.0)  # noqa: E731
    return xr.Dataset(
        dict(final_pairs=(("side", "pair_slot"), pairs),
             final_bond=("pair_slot", pad(bonded)), final_bond_normal=("pair_slot", pad(fb_n)),
             final_bond_moment=("pair_slot", pad(m_b)),
             final_radius=("particle", np.array([0.04, 0.05, 0.04, 0.04]))),
        attrs=dict(param_bond_strength=1.0e4, config_bond_moment_factor=factor))


def test_bond_load_reads_tension_and_bending_from_the_final_state():
    from snowjax.bond_load import bond_load

    r = 0.04  # R_b = min(0.04, 0.05); A_b = 2 R_b, I_b = 2/3 R_b^3
    tension = -0.8e4 * 2 * r  # Fb_n < 0: tension of 0.8 sigma_b
    moment = 0.3e4 * (2.0 / 3.0) * r**3 / r  # bending stress 0.3 sigma_b
    ds = _bonds_dataset([tension, 0.0, 0.0, 5.0], [moment, 0.0, moment, 0.0], [1, 1, 1, 0])
    out = bond_load(ds)
    assert out["n_bonds"] == 3  # the unbonded slot and the empty slot are not bonds
    assert out["loaded_fraction"] == pytest.approx(2 / 3)
    assert out["median_stress_ratio"] == pytest.approx(0.3)
    assert out["high_fraction"] == pytest.approx(1 / 3)  # only the first reaches 0.5
    assert out["bending_share_high"] == pytest.approx(0.3 / 1.1)
    no_bending = bond_load(_bonds_dataset([tension], [moment], [1], factor=0.0))
    assert no_bending["median_stress_ratio"] == pytest.approx(0.8)
    assert math.isnan(bond_load(_bonds_dataset([1.0], [0.0], [0]))["median_stress_ratio"])


def test_each_scenario_gets_one_verdict_in_order_of_strength():
    from snowjax.readings import verdicts

    tables = {
        "baseline": {"scenario_1": _row(6.9, 34.0),                       # agrees
                     "scenario_2": _row(12.0, 33.0) | {"row": "scenario_2"},  # fixed by c0
                     "scenario_3": _row(9.0, 40.0, spread=(1.5, 4.0)),    # within 2 std
                     "scenario_7": _row(20.0, 60.0, spread=(1.0, 1.0))},  # nothing helps
        "c0": {"scenario_2": _row(7.2, 31.0), "scenario_7": _row(19.0, 61.0)},
        "a": {"scenario_7": _row(18.0, 58.0)},
    }
    got = verdicts(tables)
    assert got == {"scenario_1": "agrees under the defaults",
                   "scenario_2": "reproduced under reading c0",
                   "scenario_3": "within the seed spread",
                   "scenario_7": "unexplained by any reading tried (c0, a)"}


def test_reading_of_names_each_reading_by_its_own_settings_and_the_defaults_by_none():
    from snowjax.cli import with_settings
    from snowjax.readings import READINGS, reading_of
    from snowjax.spec import RunSpec

    assert reading_of(RunSpec()) == ""
    for name, items in READINGS.items():
        words = reading_of(with_settings(RunSpec(), list(items)))
        got = dict(w.split("=") for w in words.split(", ")) if words else {}
        want = dict(i.split("=") for i in items)
        assert got.keys() == want.keys(), name
        for key in want:  # "0.5" and "0.5", "10" and "10", "ball" and "ball"
            assert got[key] == want[key] or float(got[key]) == float(want[key]), (name, key)
