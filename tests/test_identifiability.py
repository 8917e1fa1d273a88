"""benchmarks/identifiability.py: its options reach the map it writes, bad ones are refused."""

import json
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from .helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ident():
    return load_benchmark("identifiability")


def test_a_quick_map_runs_the_given_protocol_on_the_grid_it_states(ident, tmp_path, capsys):
    out = tmp_path / "map"
    ident.main(["front", "--quick", "--n", "3", "--span", "0.5", "--spinup", "0.1",
                "--average", "0.2", "--cpu-devices", "0", "--out", str(out)])
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["members"] == 18
    with xr.open_dataset(out.with_suffix(".nc")) as ds:
        assert ds.attrs["spinup_s"] == 0.1 and ds.attrs["average_s"] == 0.2
        assert ds.attrs["warm_from"] == "" and ds.attrs["quick"] == 1
        c0, c1 = ds["slice0_chi2"].values, ds["slice1_chi2"].values
        # both slices pass through the centre: the same member, so the same chi2 exactly
        assert np.isfinite(c0[1, 1]) and c0[1, 1] == c1[1, 1]
        u = np.log([ds.attrs["centre_eta_a"], ds.attrs["centre_eta_f"]])
        np.testing.assert_allclose(ds["slice0_x"].values, u[0] + np.array([-0.5, 0, 0.5]))
        np.testing.assert_allclose(ds["slice0_y"].values, u[1] + np.array([-0.5, 0, 0.5]))
        assert int(np.sum(ds["slice0_error"].values != 0)) + int(
            np.sum(ds["slice1_error"].values != 0)) == sum(
            v["failed"] for v in line["identifiability"].values())
    assert out.with_suffix(".png").is_file()


@pytest.mark.parametrize("args, message", [
    (["--quick", "--warm-from", "x.nc"], "--warm-from is for full size"),
    (["--warm-from", "no_such_file.nc"], "no such file"),
    (["--n", "2"], "--n must be >= 3"),
    (["--span", "0"], "--span must be > 0"),
    (["--quick", "--spinup", "-1"], "spinup"),
    (["--quick", "--average", "0"], "average"),
])
def test_bad_options_are_refused_with_what_is_allowed(ident, tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as e:
        ident.main(["front", "--cpu-devices", "0", "--out", str(tmp_path / "m"), *args])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
