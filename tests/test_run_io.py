"""End to end: a quick run through the CLI, the netCDF file, rerun from the file, interrupts."""

import dataclasses

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from snowjax import engine
from snowjax.cli import app, quick_spec
from snowjax.io import read_dataset, result_to_dataset, spec_from_dataset, write_dataset
from snowjax.rollout import steady_state
from snowjax.run import RunSpec, run

cli = CliRunner()
TINY = dict(t_min=0.3, t_max=0.6, record_duration=0.3, steady_window=0.3)


@pytest.fixture(scope="module")
def quick_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "s1.nc"
    res = cli.invoke(app, ["run", "--scenario", "1", "--quick", "--t-max", "0.6",
                           "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    return out


def test_dataset_contract(quick_file):
    ds = read_dataset(quick_file)
    for name in ("velocity", "velocity_std", "pressure", "volume_fraction", "bond_fraction"):
        assert ds[name].dims == ("height",)
        assert "units" in ds[name].attrs and "long_name" in ds[name].attrs
    assert ds["kinetic_energy"].dims == ("time",)
    assert ds["height"].attrs["units"] == "m"
    assert "ground" in ds["height"].attrs["long_name"]
    assert ds.attrs["eta_a"] == 0.1 and ds.attrs["eta_f"] == 10.0 and ds.attrs["mu_g"] == 0.5
    assert "snowjax" in ds.attrs["history"] and ds.attrs["snowjax_version"]
    assert ds.attrs["sigma_ref_Pa"] > 0
    # F_a and sigma_b follow from eta through <sigma> (paper Eqs 3-4)
    r_mean = 0.5 * (ds.attrs["config_r_min"] + ds.attrs["config_r_max"])
    assert ds.attrs["bond_force_F_a_N"] == pytest.approx(
        ds.attrs["sigma_ref_Pa"] * 2 * r_mean / 0.1)
    assert ds.attrs["bond_strength_sigma_b_Pa"] == pytest.approx(ds.attrs["sigma_ref_Pa"] / 10)
    # <sigma> = M g cos(theta) / (2 L), with M from the file's mass-conserving density
    y, rho = ds["height"].values, ds["density"].values
    dy, length = float(y[1] - y[0]), ds.attrs["config_length"]
    mass = float(np.sum(rho) * dy * length)
    g_n = ds.attrs["param_gravity"] * np.cos(ds.attrs["param_slope"])
    assert ds.attrs["sigma_ref_Pa"] == pytest.approx(mass * g_n / (2 * length), rel=1e-5)
    # a flowing column: it moves downslope in every bin with material, the profile's
    # mass-weighted mean is the recorded mean velocity (measured 1.80 and 1.80 m/s), and the
    # column gains at most g sin(theta) per second (the ground only holds it back)
    v = ds["velocity"].values
    body = np.isfinite(v)
    assert body.sum() >= 8 and np.all(v[body] > 0)
    frames = int(ds.attrs["frames"])
    series = ds["mean_velocity"].values
    assert float(np.sum(rho[body] * v[body]) / np.sum(rho[body])) == pytest.approx(
        float(np.mean(series[-frames:])), rel=0.03)
    gain = np.diff(series) / np.diff(ds["time"].values)
    g_t = ds.attrs["param_gravity"] * np.sin(ds.attrs["param_slope"])
    assert np.max(gain) < g_t, (gain, g_t)  # measured 2.6 against 4.1 m/s2
    # the lowest bin carries the weight above it. One 10-frame bin at this size holds that only
    # to the force chains' scatter: over packings 0-5 it carried 1.26, 0.97, 1.05, 0.93, 1.11
    # and 0.96 times the weight (mean 1.05, sd 0.12; 2026-12-21, before the rebuild fix; an
    # earlier CPU's rounding gave 1.02 for packing 0), so the check is at 3 sd. It catches a
    # stress off by a factor (the bin area, a pair counted twice), not a 10 % bias; the
    # bin-by-bin lithostatic check below needs a steady full-size run
    k = int(np.argmax(body))
    above = g_n * (0.5 * rho[k] + np.sum(rho[k + 1 :])) * dy
    assert ds["stress_yy"].values[k] == pytest.approx(above, rel=0.36)
    # the mass-conserving volume fraction is physical everywhere, including next to the ground
    phi = ds["volume_fraction"].values
    assert np.nanmax(phi) < 0.95 and np.nanmax(phi) > 0.5


@pytest.mark.xfail(strict=True, reason=(
    "at CI size (124 disks, 10 frames over 1 s of a transient flow) sigma_yy is carried by a "
    "few force chains: bins deviate from the lithostatic g cos(theta) int rho dy by up to 45 % "
    "(2026-12-17), and the pressure is not monotone; a tight check needs a steady, full-size "
    "run (snowjax reproduce)"))
def test_stress_is_lithostatic_bin_by_bin(quick_file):
    ds = read_dataset(quick_file)
    y, rho = ds["height"].values, ds["density"].values
    dy = float(y[1] - y[0])
    g_n = ds.attrs["param_gravity"] * np.cos(ds.attrs["param_slope"])
    body = np.flatnonzero(np.isfinite(ds["velocity"].values))[:-2]  # not the dilute top
    above = np.array([g_n * (0.5 * rho[k] + np.sum(rho[k + 1 :])) * dy for k in body])
    np.testing.assert_allclose(ds["stress_yy"].values[body], above, rtol=0.1)
    assert np.all(np.diff(ds["pressure"].values[body]) <= 0)


def test_netcdf_round_trip(quick_file, tmp_path):
    ds = read_dataset(quick_file)
    again = tmp_path / "again.nc"
    write_dataset(ds, again)
    xr.testing.assert_identical(read_dataset(again), ds)
    assert not (tmp_path / "again.nc.part").exists()


def test_file_alone_is_enough_to_rerun(quick_file, tmp_path):
    ds = read_dataset(quick_file)
    spec = spec_from_dataset(ds)
    assert spec.eta_a == 0.1 and spec.config.length == 0.96 and spec.start.v_ini == 1.0
    out = tmp_path / "rerun.nc"
    res = cli.invoke(app, ["run", "--from", str(quick_file), "--out", str(out),
                           "--no-progress"])
    assert res.exit_code == 0, res.output
    ds2 = read_dataset(out)
    # same seed, same spec, same dtype on the same machine: the same numbers
    np.testing.assert_allclose(ds2["velocity"].values, ds["velocity"].values, equal_nan=True)


def test_plot_writes_png(quick_file, tmp_path):
    out = tmp_path / "s1.png"
    res = cli.invoke(app, ["plot", str(quick_file), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 10_000


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--eta-a", "-1"], "eta_a must be in (0, inf)"),
        (["--mu-g", "1.5"], "mu_g must be in [0, 1]"),
        (["--scenario", "9"], "1 to 7"),
        (["--dt", "0.01"], "stability limit"),
        (["--rule", "fuzzy"], "unknown bond rule"),
        (["--time-step", "pfc-auto", "--dt", "1e-4"], "--dt needs --time-step fixed"),
        (["--time-step", "auto"], "time_step must be one of"),
        (["--set", "bogus=1"], "unknown setting(s) ['bogus']"),
        (["--set", "params.bond_force=3"], "set by each job or member"),
        (["--set", "dtype=float64"], "--set dtype=...: give it with --dtype"),
        (["--set", "time_step=pfc-auto"], "--set time_step=...: give it with --time-step"),
        (["--set", "dt=5e-5"], "--set dt=...: give it with --dt"),
        (["--set", "bond_formation=sometimes"], "bond_formation must be one of"),
    ],
)
def test_cli_bad_input(args, needle, tmp_path):
    res = cli.invoke(app, ["run", "--quick", "--out", str(tmp_path / "x.nc"), "--no-progress",
                           *args])
    assert res.exit_code == 2
    assert needle in res.output
    assert not (tmp_path / "x.nc").exists()


def test_a_reading_given_with_set_reaches_the_run_spec(monkeypatch, tmp_path):
    import snowjax.run as run_mod

    seen = []

    def capture(spec, out, **kw):
        seen.append(spec)
        raise run_mod.Done("captured")

    monkeypatch.setattr(run_mod, "run_to_file", capture)
    res = cli.invoke(app, ["run", "--scenario", "3", "--quick", "--out", str(tmp_path / "x.nc"),
                           "--set", "bond_moment_factor=0.5", "--set",
                           "params.stiffness_ratio=2", "--no-progress"])
    assert res.exit_code == 0 and "captured" in res.output, res.output
    (spec,) = seen
    assert spec.config.bond_moment_factor == 0.5 and spec.params.stiffness_ratio == 2.0
    # the scenario's own values and the quick column are kept
    assert (spec.eta_a, spec.eta_f, spec.config.length) == (2.2, 0.9, 0.96)


def test_interrupt_keeps_what_was_done(monkeypatch, tmp_path):
    calls = {"n": 0}
    original = engine.BatchEngine.run_chunk

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(engine.BatchEngine, "run_chunk", flaky)
    spec = dataclasses.replace(quick_spec(RunSpec()), **TINY)
    result = run(spec, progress=False)
    assert result.status == "interrupted"
    assert result.kinetic_energy.size == 3
    path = write_dataset(result_to_dataset(result), tmp_path / "int.nc")
    ds = read_dataset(path)
    assert ds.attrs["status"] == "interrupted" and ds["kinetic_energy"].size == 3


def test_steady_state_detects_plateau_not_transient():
    rng = np.random.default_rng(0)
    t = np.arange(0, 200, 0.1)
    tau = 30.0
    ke = 1e5 * (1 - 0.9 * np.exp(-t / tau)) * (1 + 0.03 * rng.standard_normal(t.size))
    early = steady_state(t[t < 40], ke[t < 40])
    late = steady_state(t[t < 180], ke[t < 180])
    assert not early.steady and early.relative_drift > 0.1
    assert late.steady and late.relative_drift < 0.03
    stopped = steady_state(t[:300], np.full(300, 1e-6))
    assert stopped.steady
    # a shoulder (flat for 10 s) followed by a decay is not a plateau once both windows are seen
    shoulder = np.where(t < 15, 1.0, np.exp(-(t - 15) / 10)) * 1e5
    assert not steady_state(t[t < 25], shoulder[t < 25]).steady


def test_steady_state_with_too_few_samples_per_window_is_not_steady():
    t = np.arange(0, 5, 1.0)
    assert not steady_state(t, np.ones_like(t), window=1.0).steady
