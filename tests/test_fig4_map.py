"""benchmarks/fig4_map.py: the steady Fig 4 map's table from the sweep files in docs/results."""

import json
from pathlib import Path

import pytest

from .helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [ROOT / "docs" / "results" / f"fig4_steady_exact_s{k}.nc" for k in (0, 1)]


@pytest.fixture(scope="module")
def fig4():
    return load_benchmark("fig4_map")


def test_the_table_names_each_seeds_regime_and_a_reading_agrees_with_itself(fig4, capsys):
    assert fig4.main([*map(str, SEEDS), "--against", *map(str, SEEDS)]) == 0
    text = capsys.readouterr().out
    line = json.loads(text.strip().splitlines()[-1])
    assert line["members"] == 25 and line["agree"] == 25
    # the two members on the boundary differ between the seeds, and the table says so
    assert line["regimes"]["3,0.3"] == ["two-layer", "stopped"]
    assert "| 3 | stopped | seed 0 two-layer, seed 1 stopped" in text
    # a cell that flows in both seeds: mean +- std of its slip / surface velocities
    assert "sheared 6.9 +- 0.1 / 34.8 +- 0.3" in text


def test_the_seed_order_matters_to_the_comparison(fig4, capsys):
    assert fig4.main([*map(str, SEEDS), "--against", *map(str, SEEDS[::-1])]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["agree"] == 23  # the two boundary members swap


def test_a_ground_friction_the_files_lack_is_refused(fig4):
    with pytest.raises(SystemExit, match=r"no member at mu_g = 0.3 \(it has \[0.5\]\)"):
        fig4.main([str(SEEDS[0]), "--mu-g", "0.3"])
