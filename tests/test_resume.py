"""The one loop: a batch of one equals the plain procedure; SIGTERM and kills resume exactly;
finished, foreign and corrupt files are answered in one line."""

import dataclasses
import json
import os
import signal

import numpy as np
import pytest
from typer.testing import CliRunner

from snowjax.checkpoint import checkpoint_path
from snowjax.cli import app, quick_spec
from snowjax.io import read_dataset
from snowjax.run import Done, RunSpec, run_to_file
from tests.reference_run import reference_run

cli = CliRunner()
TINY = dict(t_min=0.3, t_max=0.6, record_duration=0.3, steady_window=0.1)


def spec64(**kw):
    s = dataclasses.replace(quick_spec(RunSpec(eta_a=0.5, eta_f=2.0, ground_friction=0.4)),
                            **TINY, **kw)
    return dataclasses.replace(s, config=s.config.replace(dtype="float64"))


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The uninterrupted run of ``spec64()`` written by run_to_file."""
    out = tmp_path_factory.mktemp("whole") / "whole.nc"
    res, _ = run_to_file(spec64(), out, progress=False)
    return res, read_dataset(out)


def _same(a, b):
    """Results equal bit for bit: series, profiles, final positions, contact history."""
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.kinetic_energy, b.kinetic_energy)
    np.testing.assert_array_equal(a.profiles.velocity, b.profiles.velocity)
    np.testing.assert_array_equal(a.profiles.pressure, b.profiles.pressure)
    np.testing.assert_array_equal(a.final_position, b.final_position)
    np.testing.assert_array_equal(a.final_bond, b.final_bond)
    assert a.status == b.status and a.steps == b.steps


def test_batch_of_one_equals_the_plain_procedure(whole):
    """fp64, quick column, 0.9 s: every observable, profile and final position of ``run``
    (one member of the batched loop) equals the plain unbatched procedure bit for bit."""
    res = whole[0]
    times, series, prof, state, status = reference_run(spec64())
    assert res.steps > 5000 and status == res.status
    np.testing.assert_array_equal(res.times, times)
    np.testing.assert_array_equal(res.kinetic_energy, series[:, 0])
    np.testing.assert_array_equal(res.bonds, series[:, 3])
    np.testing.assert_array_equal(res.profiles.velocity, prof.velocity)
    np.testing.assert_array_equal(res.profiles.stress_xy, prof.stress_xy)
    np.testing.assert_array_equal(res.final_position, np.asarray(state.position))
    assert int(np.asarray(state.rebuilds)) > 0  # the rebuild paths were exercised


def test_sigterm_writes_an_interrupted_file_and_the_same_command_resumes(whole, tmp_path):
    out = tmp_path / "t.nc"
    seen = []

    def terminate_at_chunk_4(ev):
        seen.append(ev.observation.time)
        if len(seen) == 4:
            os.kill(os.getpid(), signal.SIGTERM)

    first, ds = run_to_file(spec64(), out, progress=False, on_chunk=terminate_at_chunk_4)
    assert first.status == "interrupted" and ds.attrs["status"] == "interrupted"
    assert read_dataset(out)["kinetic_energy"].size == 4  # the chunks done are written
    assert checkpoint_path(out).exists()
    again, ds2 = run_to_file(spec64(), out, progress=False)
    _same(again, whole[0])
    assert "resumed at t = 0.4 s" in ds2.attrs["history"]
    assert not checkpoint_path(out).exists()
    with pytest.raises(Done, match="finished run"):
        run_to_file(spec64(), out, progress=False)


def test_a_killed_run_resumes_from_its_last_checkpoint(whole, tmp_path):
    out = tmp_path / "k.nc"
    n = []

    def die_at_chunk_6(ev):
        n.append(1)
        if len(n) == 6:
            raise SystemExit("killed")  # nothing after this point is written, as with SIGKILL

    with pytest.raises(SystemExit):
        run_to_file(spec64(), out, progress=False, on_chunk=die_at_chunk_6,
                    checkpoint_every=0.0)
    assert not out.exists() and checkpoint_path(out).exists()
    again, ds = run_to_file(spec64(), out, progress=False)
    _same(again, whole[0])
    assert "resumed at t = 0.5 s" in ds.attrs["history"]


def test_a_resume_with_other_settings_is_refused_naming_the_difference(tmp_path):
    out = tmp_path / "o.nc"

    def stop(ev):
        raise KeyboardInterrupt

    run_to_file(spec64(), out, progress=False, on_chunk=stop)
    with pytest.raises(ValueError, match="ground_friction: 0.4 .* vs 0.3"):
        run_to_file(spec64(ground_friction=0.3), out, progress=False)


def test_files_that_are_not_results_get_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.nc"
    bad.write_text("not netCDF")
    for args in (["plot", str(bad)], ["run", "--from", str(bad), "--out", str(tmp_path / "x.nc")],
                 ["plot", str(tmp_path / "missing.nc")]):
        res = cli.invoke(app, args)
        assert res.exit_code == 2, res.output
        assert "Traceback" not in res.output and res.exception is None or isinstance(
            res.exception, SystemExit)
        line = [x for x in res.output.splitlines() if x.startswith("error:")]
        assert len(line) == 1 and str(tmp_path) in line[0], res.output
    foreign = tmp_path / "foreign.nc"
    import xarray as xr

    xr.Dataset({"a": ("x", [1.0])}).to_netcdf(foreign)
    res = cli.invoke(app, ["plot", str(foreign)])
    assert res.exit_code == 2 and "not a snowjax result file" in res.output


def test_a_corrupt_checkpoint_is_named(tmp_path):
    from snowjax.checkpoint import CheckpointError, load, save

    p = tmp_path / "c.checkpoint"
    p.write_bytes(b"\x80\x04garbage")
    with pytest.raises(CheckpointError, match="not a readable snowjax checkpoint"):
        load(p, "{}")
    save(p, json.dumps({"a": 1}), {0: None})
    with pytest.raises(CheckpointError, match="a: 1 .checkpoint. vs 2 .now."):
        load(p, json.dumps({"a": 2}))


def test_an_interrupted_sweep_marks_its_live_members_and_resumes_them(tmp_path, monkeypatch):
    """A sweep stopped by an interrupt writes its live members as "interrupted" (the finished
    ones complete); the same call then runs only those and the pending ones."""
    from snowjax import engine as engine_mod
    from snowjax.sweep import SweepSpec, run_members, run_sweep
    from tests.test_sweep import BASE, lattice_column

    base = dataclasses.replace(BASE, t_min=0.01, t_max=0.01, record_duration=0.01)
    sw = SweepSpec((0.3, 3.0), (1.0,), (0.3, 0.5), base=base, batch_size=2)
    column = lattice_column(base.config)
    calls = {"n": 0}
    real = engine_mod.BatchEngine.run_chunk

    def stop_at_chunk_4(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:  # members 1-2 are done after 3 chunks, members 3-4 are running
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(engine_mod.BatchEngine, "run_chunk", stop_at_chunk_4)
    out = tmp_path / "s.nc"
    first = run_sweep(sw, out=out, column=column)
    status = list(read_dataset(out)["status"].values.ravel())
    assert status == list(first["status"].values.ravel())
    assert status[:2] == ["not-steady", "not-steady"] and status[2:] == ["interrupted"] * 2
    monkeypatch.setattr(engine_mod.BatchEngine, "run_chunk", real)
    ran = []
    import snowjax.sweep as sweep_mod

    monkeypatch.setattr(sweep_mod, "run_members",
                        lambda *a, **k: ran.append(list(a[2])) or run_members(*a, **k))
    assert checkpoint_path(out).exists()
    resumed = []
    import snowjax.rollout as rollout_mod

    real_rollout = rollout_mod.rollout
    monkeypatch.setattr(sweep_mod, "rollout", lambda eng, mems, *a, **k: resumed.extend(
        m.progress is not None for m in mems) or real_rollout(eng, mems, *a, **k))
    again = run_sweep(sw, out=out, column=column)
    assert ran == [[(1, 0, 0), (1, 0, 1)]]
    assert resumed == [True, True]  # both continue from the checkpoint, not from the start
    assert all(s == "not-steady" for s in again["status"].values.ravel())
    assert not checkpoint_path(out).exists()


def test_a_signal_stops_every_threads_rollout_and_is_raised_once_they_end(whole):
    """Under terminate_as_interrupt, a SIGTERM while two runs go on in in_threads' workers ends
    each at its next chunk ("interrupted", before the whole run's end), starts no lane's next
    job, and is raised as one KeyboardInterrupt after both threads end; without a signal the
    results come in order, lane by lane."""
    from snowjax.rollout import in_threads, terminate_as_interrupt
    from snowjax.run import run

    n_whole = whole[1]["kinetic_energy"].size
    got = {}

    def job(k, signal_at):
        seen = []

        def count(ev):
            seen.append(ev.observation.time)
            if len(seen) == signal_at:
                os.kill(os.getpid(), signal.SIGTERM)

        got[k] = run(spec64(), progress=False, on_chunk=count)
        return k, got[k].status

    with terminate_as_interrupt(), pytest.raises(KeyboardInterrupt):
        in_threads(job, [[(0, 2), (2, -1)], [(1, -1)]])
    assert sorted(got) == [0, 1]  # lane 0's second job was not started
    for res in got.values():
        assert res.status == "interrupted" and len(res.times) < n_whole
    assert in_threads(lambda k: k * k, [[(3,), (4,)], [(5,)]]) == [[9, 16], [25]]
