"""Every netCDF file snowjax writes passes the IOOS compliance checker's CF 1.10 suite."""

import dataclasses
import json

import pytest

from snowjax.cli import quick_spec
from snowjax.run import RunSpec, run_to_file

checker = pytest.importorskip("compliance_checker.runner")


def cf_errors(path, tmp_path) -> list[str]:
    """The checker's high-priority (error) messages for ``path``."""
    suite = checker.CheckSuite()
    suite.load_all_available_checkers()
    report = tmp_path / (path.name + ".json")
    checker.ComplianceChecker.run_checker(str(path), ["cf:1.10"], 0, "normal",
                                          output_filename=str(report), output_format="json")
    result = json.loads(report.read_text())["cf:1.10"]
    return [m for item in result.get("high_priorities", []) for m in item.get("msgs", [])]


def test_a_quick_run_file_is_cf_clean(tmp_path):
    spec = dataclasses.replace(quick_spec(RunSpec()), t_min=0.2, t_max=0.2,
                               record_duration=0.2, steady_window=0.1)
    out = tmp_path / "run.nc"
    run_to_file(spec, out, progress=False)
    assert cf_errors(out, tmp_path) == []


def test_a_quick_sweep_file_is_cf_clean(tmp_path):
    from snowjax.sweep import SweepSpec, run_sweep
    from tests.test_sweep import BASE, lattice_column

    base = dataclasses.replace(BASE, t_min=0.01, t_max=0.01, record_duration=0.01)
    sw = SweepSpec((0.3, 3.0), (1.0,), (0.3,), base=base, batch_size=2)
    out = tmp_path / "sweep.nc"
    run_sweep(sw, out=out, column=lattice_column(base.config))
    assert cf_errors(out, tmp_path) == []


def test_the_checker_finds_what_it_is_asked_to(tmp_path):
    """The check itself bites: a coordinate with a _FillValue and time in plain seconds."""
    import numpy as np
    import xarray as xr

    bad = tmp_path / "bad.nc"
    xr.Dataset({"ke": ("time", np.ones(3), {"units": "J m-1"})},
               coords={"time": ("time", np.arange(3.0), {"units": "s"})},
               attrs={"Conventions": "CF-1.10"}).to_netcdf(bad)
    errors = " ".join(cf_errors(bad, tmp_path))
    assert "_FillValue" in errors and "standard_name='time'" in errors


def test_a_profile_file_is_cf_clean(tmp_path):
    from inversion.profiles import load_default, save_profile

    out = save_profile(load_default("front"), tmp_path / "front.nc")
    assert cf_errors(out, tmp_path) == []
