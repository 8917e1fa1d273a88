"""Batched sweeps: vmap consistency with single runs, per-member failures, the Dataset, the
`snowjax sweep` command and its resume, and the batch split over two host devices."""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

import snowjax.sweep as sweep_mod
from snowjax.engine import stack
from snowjax.params import Config
from snowjax.rollout import Member, Protocol, rollout
from snowjax.run import RunSpec
from snowjax.setup import Column, Start
from snowjax.state import describe_error
from snowjax.step import simulator
from snowjax.sweep import BatchEngine, SweepSpec
from snowjax.system import make_system

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def lattice_column(config: Config, seed: int = 0, rows: int = 8) -> Column:
    """A cheap stand-in for the packing (no FIRE/anneal compile): ``rows`` rows of slightly
    polydisperse disks on a triangular lattice over the ground row, ~12 per row at L = 0.96 m."""
    rng = np.random.default_rng(seed)
    nx = int(round(config.length / 0.08))
    pos = np.concatenate([np.stack([(np.arange(nx) + 0.5 * ((k + 1) % 2)) * config.length / nx,
                                    np.full(nx, 0.0689 * (k + 1))], -1) for k in range(rows)])
    radii = rng.uniform(0.0385, 0.0415, pos.shape[0])
    ng = config.n_ground
    ground = np.stack([(np.arange(ng) + 0.5) * 2 * config.ground_radius, np.zeros(ng)], -1)
    radius = np.concatenate([radii, np.full(ng, config.ground_radius)])
    mobile = np.arange(radius.size) < pos.shape[0]
    system = make_system(radius, mobile, config)
    return Column(system, np.concatenate([pos, ground]), int(pos.shape[0]), 0.8, 0.0, seed)


def queue(engine, values, **kw):
    """Members (eta_a, eta_f, mu_g) of ``engine.spec`` through the one rollout loop."""
    v = np.asarray(values, float).reshape(-1, 3)
    p = engine.params(v[:, 0], v[:, 1], v[:, 2])
    mems = [Member(dataclasses.replace(engine.spec, eta_a=a, eta_f=f, ground_friction=g),
                   jax.tree_util.tree_map(lambda x, k=k: x[k], p), reset_clock=True)
            for k, (a, f, g) in enumerate(v)]
    return rollout(engine, mems, Protocol.of(engine.spec), **kw)


def series(r):
    """[chunks, 5] observables of a RunResult."""
    return np.stack([r.kinetic_energy, r.mean_velocity, r.max_velocity, r.bonds, r.contacts], 1)


CFG = Config(length=0.96, height=0.6, dtype="float64", dt=1e-4)
BASE = RunSpec(config=CFG, rule="smooth", width=0.1, start=Start(v_ini=1.0, bonded=True),
               t_min=0.02, t_max=0.03, record_interval=0.01, record_duration=0.02,
               steady_window=0.02)


@pytest.fixture(scope="module")
def column():
    return lattice_column(CFG)


def test_a_failed_members_slot_is_parked_so_later_chunks_run_without_the_select(column):
    # run_chunk replays a chunk in which a member fails with the per-member select; the
    # rollout then gives the emptied slot a clean member's copy, so the next chunks run
    # without the select and the healthy members still finish
    engine = BatchEngine(column, BASE)
    params = engine.params([0.3, 0.3], [1.0, 1.0], [0.5, 0.5])
    bad = params._replace(youngs_modulus=jnp.asarray([params.youngs_modulus[0], 1e11]))
    guards = []
    real = engine._chunk_fn

    def spy(n_steps, batch, guard=True):
        guards.append(guard)
        return real(n_steps, batch, guard)

    engine._chunk_fn = spy
    specs = [dataclasses.replace(BASE, eta_a=0.3, eta_f=1.0, ground_friction=0.5)] * 2
    res = rollout(engine, [Member(sp, jax.tree_util.tree_map(lambda v, k=k: v[k], bad),
                                  reset_clock=True) for k, sp in enumerate(specs)],
                  Protocol.of(BASE), slots=2, refill=False)
    assert res[1].status.startswith("failed") and not res[0].status.startswith("failed")
    # the failing chunk: unguarded, then replayed guarded; every later chunk unguarded
    assert guards[:2] == [False, True] and len(guards) > 2 and not any(guards[2:]), guards


def test_batch_equals_one_by_one_and_a_failing_member_is_isolated(column):
    engine = BatchEngine(column, BASE)
    good = engine.params([0.3, 3.0], [1.0, 0.3], [0.5, 0.3])
    # member 2 is unstable: E = 1e11 Pa makes dt ~ 20 / omega (it blows up within a few steps)
    bad = jax.tree_util.tree_map(lambda v: v[:1], good)._replace(
        youngs_modulus=jnp.asarray([1e11], jnp.float64))
    params = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), good, bad)
    states = engine.init(3)
    for _ in range(2):
        states, obs = engine.run_chunk(states, params, 50)
    err = np.asarray(states.error)
    assert err[0] == 0 and err[1] == 0 and err[2] != 0
    assert np.all(np.isfinite(np.asarray(states.position[2])))  # frozen at its last good state
    assert int(states.step[2]) < 100 and int(states.step[0]) == 100
    assert int(np.asarray(states.rebuilds)[:2].max()) >= 1  # rebuilds happened in the batch
    # a full batch run names the failure and its time, the last good step's (frozen) time
    specs = [dataclasses.replace(BASE, eta_a=a, eta_f=f, ground_friction=g)
             for a, f, g in ((0.3, 1.0, 0.5), (3.0, 0.3, 0.3), (0.3, 1.0, 0.5))]
    res = rollout(engine, [Member(sp, jax.tree_util.tree_map(lambda v, k=k: v[k], params),
                                  reset_clock=True) for k, sp in enumerate(specs)],
                  Protocol.of(BASE), slots=3, refill=False)
    assert not any(r.status.startswith("failed") for r in res[:2])
    t_fail = (res[2].steps + 1) * CFG.dt  # the step after the frozen state
    assert res[2].steps == int(states.step[2]), res[2].status
    assert res[2].error_code == int(err[2]), res[2].status
    assert res[2].status == f"failed at t = {t_fail:.4g} s: {describe_error(int(err[2]))}"

    # the same members alone, with the plain simulator (its own lax.cond rebuilds). The batch
    # sums forces in another order (vmapped scatter-add), and the bonded packing amplifies the
    # rounding by ~1e3 per 100 steps (1e-18 after 20 steps, 1e-15 m after 100, 1e-7 m after 300):
    # hence a short horizon and tolerances ~1e4 above the observed differences
    sim = simulator(column.system, CFG, engine.rule)
    run = jax.jit(lambda s, p: jax.lax.fori_loop(0, 100, lambda k, s: sim.step_fn(s, p), s))
    for m in range(2):
        p = jax.tree_util.tree_map(lambda v, m=m: v[m], params)
        alone = run(engine.start, p)
        assert int(alone.error) == 0
        assert int(alone.rebuilds) == int(states.rebuilds[m])
        np.testing.assert_allclose(np.asarray(states.position[m]), np.asarray(alone.position),
                                   rtol=0, atol=1e-11)
        np.testing.assert_allclose(np.asarray(states.velocity[m]), np.asarray(alone.velocity),
                                   rtol=0, atol=1e-8)
        np.testing.assert_allclose(np.asarray(states.history.bond[m]),
                                   np.asarray(alone.history.bond), atol=1e-10)
    # and the members differ from each other (the batch is not one run copied)
    assert abs(obs[0, 3] - obs[1, 3]) > 1.0


def test_a_failed_member_stays_exactly_at_its_last_good_step(column):
    """A member that fails inside a chunk must be frozen at the state of the step before its
    failure (not at the chunk's start, not after the failing step), and the other members must
    go on. Two compiled programs (chunks of 37 steps and of 1) round differently (~2e-15 m here,
    float64), while consecutive steps differ by ~1e-4 m: a tolerance of 1e-12 m tells the steps
    apart."""
    engine = BatchEngine(column, BASE)
    good = engine.params([0.3], [1.0], [0.5])
    # E = 1.25e8 Pa (10 times the set-up's) fails a few steps in, inside the first block
    bad = good._replace(youngs_modulus=jnp.asarray([1.25e8], jnp.float64))
    params = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), good, bad)
    states = engine.init(2)
    for _ in range(3):
        states, _ = engine.run_chunk(states, params, 37)
    last = int(states.step[1])
    assert int(states.error[0]) == 0 and int(states.error[1]) != 0
    assert 0 < last < 111 and int(states.step[0]) == 111
    assert last % 37 != 0  # inside a chunk: the chunk's start is not the answer
    # the same two members for exactly `last` steps, in single-step chunks (no block): nothing
    # fails, and member 1 must equal its frozen state above
    again = engine.init(2)
    for _ in range(last):
        before, (again, _) = again, engine.run_chunk(again, params, 1)
    assert int(again.error[1]) == 0
    tol = {"position": 1e-12, "velocity": 1e-9, "angular_velocity": 1e-7}
    for name, atol in tol.items():
        np.testing.assert_allclose(np.asarray(getattr(states, name)[1]),
                                   np.asarray(getattr(again, name)[1]), rtol=0, atol=atol,
                                   err_msg=name)

    def bonds(st):  # {(i, j): bond state} of member 1 (the tables may differ in size)
        one = jax.tree_util.tree_map(lambda x: x[1], st)
        pairs, bond = np.asarray(one.pairs), np.asarray(one.pair_history.bond)
        return {(int(i), int(j)): float(b) for i, j, b in zip(*pairs, bond, strict=True) if b}

    frozen, ref = bonds(states), bonds(again)
    assert frozen.keys() == ref.keys() and len(ref) > 10
    assert max(abs(frozen[k] - ref[k]) for k in ref) < 1e-9
    # and the step before is clearly another state (the tolerance tells steps apart)
    assert np.max(np.abs(np.asarray(states.position[1] - before.position[1]))) > 1e-7


def test_the_queue_shrinks_its_batch_when_slots_fall_idle_and_results_do_not_change(column):
    """Three members through 2 slots: the third joins when the first two finish (100 steps
    each), and the batch then shrinks to it alone instead of stepping the idle slot. Every
    member's series and final state equal a run of that member alone (float64, 100 steps:
    the batch's other summation order leaves ~1e-15 m, see the test above; 3e-10 m after 200)."""
    base = dataclasses.replace(BASE, t_min=0.005, t_max=0.005, record_interval=0.0025,
                               record_duration=0.005)
    values = [[0.3, 1.0, 0.5], [3.0, 0.3, 0.5], [1.0, 1.0, 0.3]]
    # shrink_after=0: shrink as soon as a slot is idle (default: once the idle slots have cost
    # one compilation's wall time); a huge value never shrinks
    queued = queue(BatchEngine(column, base), values, slots=2, shrink_after=0.0)
    assert [r.batch_size for r in queued] == [2, 2, 1]
    kept = queue(BatchEngine(column, base), values, slots=2, shrink_after=1e9)
    assert [r.batch_size for r in kept] == [2, 2, 2]
    np.testing.assert_allclose(series(kept[2]), series(queued[2]), rtol=1e-7, atol=1e-9)
    assert all(r.steps == 100 for r in queued)
    for v, q in zip(values, queued, strict=True):
        a = queue(BatchEngine(column, base), [v], slots=1)[0]
        np.testing.assert_allclose(series(q), series(a), rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(q.state.position, a.state.position, rtol=0, atol=1e-12)
        np.testing.assert_allclose(q.profiles.velocity, a.profiles.velocity, rtol=1e-6,
                                   atol=1e-8)
    assert abs(queued[0].bonds[-1] - queued[1].bonds[-1]) > 1.0  # the members differ


def _cli(tmp_path, monkeypatch, *extra):
    monkeypatch.setattr(sweep_mod, "build_column", lambda cfg, seed: lattice_column(cfg, seed))
    from snowjax.cli import app

    args = ["sweep", "--eta-a", "0.3,3", "--eta-f", "1", "--mu-g", "0.3,0.5", "--rule",
            "smooth", "--width", "0.1", "--quick", "--dtype", "float64", "--t-max", "0.02",
            "--record-interval", "0.01", "--record-duration", "0.01", "--batch-size", "2",
            "--no-progress", "--out", str(tmp_path / "sweep.nc"), *extra]
    return CliRunner().invoke(app, args)


def test_sweep_command_writes_the_dataset_and_resumes_without_redoing(tmp_path, monkeypatch):
    from snowjax.io import read_dataset

    calls = []  # members given to the rollout per call
    real = sweep_mod.run_members
    monkeypatch.setattr(sweep_mod, "run_members",
                        lambda *a, **k: calls.append(len(a[2])) or real(*a, **k))
    res = _cli(tmp_path, monkeypatch, "--max-batches", "1")  # "interrupted" after one batch
    assert res.exit_code == 0, res.output
    assert "2/4 members done" in res.output
    first = read_dataset(tmp_path / "sweep.nc")
    assert set(first["velocity"].dims) == {"eta_a", "eta_f", "mu_g", "height"}
    assert first["velocity"].dims == ("eta_a", "eta_f", "mu_g", "height")
    st = first["status"].values
    assert list(st.ravel()) == ["not-steady", "not-steady", "pending", "pending"]
    assert np.all(np.isnan(first["velocity"].values[1]))

    res = _cli(tmp_path, monkeypatch)  # resume: only the pending members run
    assert res.exit_code == 0, res.output
    assert calls == [2, 2]
    ds = read_dataset(tmp_path / "sweep.nc")
    assert all(s == "not-steady" for s in ds["status"].values.ravel())
    # finished members are untouched, new ones filled with profiles that start at the base
    np.testing.assert_array_equal(ds["velocity"].values[0], first["velocity"].values[0])
    v = ds["velocity"].values
    assert np.all(np.isfinite(v[..., 1])) and np.all(v[..., 1] > 0.0)
    assert np.all(ds["steps"].values == 300)
    assert ds.attrs["rule"] == "smooth" and ds.attrs["width"] == 0.1
    for name in ("final_mean_velocity", "final_bond_count", "flow_height", "error_code"):
        assert ds[name].dims == ("eta_a", "eta_f", "mu_g")
    # more ground friction, slower block; eta_a and mu_g members really differ
    vm = ds["final_mean_velocity"].values
    assert np.all(vm[:, :, 0] > vm[:, :, 1])
    # a different sweep under the same name is refused, not mixed in
    res = _cli(tmp_path, monkeypatch, "--width", "0.2")
    assert res.exit_code == 2 and "different sweep" in res.output


def test_sweep_set_gives_every_member_the_reading_and_a_resume_keeps_it(tmp_path,
                                                                        monkeypatch):
    from snowjax.io import read_dataset, spec_from_json

    res = _cli(tmp_path, monkeypatch, "--max-batches", "1", "--set", "bond_moment_factor=0.5")
    assert res.exit_code == 0, res.output
    spec = spec_from_json(read_dataset(tmp_path / "sweep.nc").attrs["snowjax_spec"])
    assert spec.config.bond_moment_factor == 0.5
    # the file is this reading's: resuming it under the default reading is refused
    res = _cli(tmp_path, monkeypatch)
    assert res.exit_code == 2 and "different sweep" in res.output
    res = _cli(tmp_path, monkeypatch, "--set", "params.ground_friction=0.1")
    assert res.exit_code == 2 and "set by each job or member" in res.output


TWO_DEVICES = textwrap.dedent("""
    import json, os, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, os.environ["SNOWJAX_TESTS"])
    from tests.test_sweep import BASE, lattice_column, CFG
    import dataclasses
    from snowjax.sweep import SweepSpec, run_sweep
    col = lattice_column(CFG)
    base = dataclasses.replace(BASE, t_min=0.01, t_max=0.01, record_duration=0.01)
    sw = SweepSpec((0.3, 3.0), (1.0,), (0.3,), base=base, batch_size=2)
    two = run_sweep(sw, column=col)
    one = run_sweep(sw, column=col, devices=jax.devices()[:1])
    from snowjax.engine import BatchEngine
    from tests.test_sweep import queue, series
    short = dataclasses.replace(base, t_min=0.005, t_max=0.005, record_interval=0.0025,
                                record_duration=0.005)
    vals = [[0.3, 1.0, 0.5], [3.0, 0.3, 0.5], [1.0, 1.0, 0.3]]
    q2 = queue(BatchEngine(col, short), vals, slots=2, shrink_after=0.0)  # the third: alone
    q1 = queue(BatchEngine(col, short, devices=jax.devices()[:1]), vals, slots=2,
               shrink_after=0.0)
    print(json.dumps({"devices": len(jax.devices()),
                      "q2": [series(r)[-1].tolist() for r in q2],
                      "q1": [series(r)[-1].tolist() for r in q1],
                      "q2_sizes": [r.batch_size for r in q2],
                      "two": two["final_mean_velocity"].values.ravel().tolist(),
                      "one": one["final_mean_velocity"].values.ravel().tolist(),
                      "bonds2": two["final_bond_count"].values.ravel().tolist(),
                      "bonds1": one["final_bond_count"].values.ravel().tolist(),
                      "status": [str(s) for s in two["status"].values.ravel()]}))
""")


def test_batch_split_over_two_host_devices_matches_one_device():
    from tests.helpers import two_device_json

    # a hang guard, not a speed check: alone it takes 166 s (2026-12-21); beside the other
    # test worker and a fit on the same two cores it ran past 300 s
    r = two_device_json(TWO_DEVICES, timeout=900, SNOWJAX_TESTS=ROOT)
    assert r["devices"] == 2
    assert all(s != "pending" and not s.startswith("failed") for s in r["status"])
    # sub-batches of 1 per device against one batch of 2: the summation order differs and the
    # packing amplifies the rounding over the 200 steps to ~1e-9 in <v> and ~2e-6 in the bond
    # sum (see the vmap test above); the two members differ by ~50 %
    np.testing.assert_allclose(r["two"], r["one"], rtol=1e-6)
    np.testing.assert_allclose(r["bonds2"], r["bonds1"], rtol=1e-4)
    assert abs(r["bonds2"][0] - r["bonds2"][1]) > 1.0  # two different members
    # the work queue on 2 devices shrinks to one member for the last one (2, 2, 1) and gives
    # the one-device observables (100 steps: rounding only)
    assert r["q2_sizes"] == [2, 2, 1]
    np.testing.assert_allclose(r["q2"], r["q1"], rtol=1e-9, atol=1e-9)


def test_sweep_spec_rejects_bad_grids():
    with pytest.raises(ValueError, match="distinct"):
        SweepSpec((1.0, 1.0), (1.0,), (0.5,), base=BASE)
    with pytest.raises(ValueError, match="eta_a must be in"):
        SweepSpec((0.0,), (1.0,), (0.5,), base=BASE)
    with pytest.raises(ValueError, match="mu_g must be in|ground friction"):
        SweepSpec((1.0,), (1.0,), (1.5,), base=BASE)


@pytest.mark.parametrize("queue", [False, True], ids=["fixed-batches", "queue"])
def test_points_run_only_the_listed_members_and_warm_starts_come_from_the_nearest(
        column, monkeypatch, queue):
    base = dataclasses.replace(BASE, t_min=0.01, t_max=0.01, record_duration=0.01)
    sw = SweepSpec.from_points([(0.3, 1.0, 0.3), (3.0, 1.0, 0.5), (3.0, 0.3, 0.5)], base=base,
                               batch_size=1)
    assert sw.shape == (2, 2, 2) and len(sw.members()) == 3
    starts = []  # the start each member took its slot with (None: the common start)
    real = sweep_mod.run_members

    def spy(engine, sw, members, refill=True, starts=None, **k):
        def record(i):
            s = starts(i)
            recorded.append(None if s is None else stack([s]))
            return s
        return real(engine, sw, members, refill=refill, starts=record, **k)

    recorded = starts
    monkeypatch.setattr(sweep_mod, "run_members", spy)
    ds = sweep_mod.run_sweep(sw, column=column, warm_start=True, queue=queue)
    assert ds.attrs["batching"] == ("queue" if queue else "fixed")
    st = ds["status"].sel(mu_g=0.5).values
    assert ds["status"].sel(eta_a=0.3, eta_f=1.0, mu_g=0.3).item() == "not-steady"
    assert sum(s == "not-requested" for s in ds["status"].values.ravel()) == 5
    assert st[1, 0] == "not-steady" and st[1, 1] == "not-steady"
    assert np.all(np.isnan(ds["velocity"].sel(eta_a=0.3, mu_g=0.5).values))
    # members run in grid order: (0.3,1,0.3) cold, then (3,0.3,0.5) from its nearest finished
    # member (0.3,1,0.3), then (3,1,0.5) from (3,0.3,0.5): log-distance 0.52 < 1.04
    assert starts[0] is None and starts[1] is not None and starts[2] is not None
    assert ds["warm_from"].sel(eta_a=3.0, eta_f=0.3, mu_g=0.5).item() == "0.3, 1, 0.3"
    assert ds["warm_from"].sel(eta_a=3.0, eta_f=1.0, mu_g=0.5).item() == "3, 0.3, 0.5"
    assert ds["warm_from"].sel(eta_a=0.3, eta_f=1.0, mu_g=0.3).item() == ""
    # a warm member starts where its source ended (positions carried, clock reset)
    assert float(np.asarray(starts[1].time)[0]) > 0.0
    assert not np.allclose(np.asarray(starts[1].position)[0], np.asarray(column.position))
    # all members share the common start without warm starts
    cold = sweep_mod.run_sweep(sw, column=column, queue=queue)
    assert all(s == "" for s in cold["warm_from"].values.ravel())
    assert not np.allclose(cold["final_mean_velocity"].sel(mu_g=0.5).values[1],
                           ds["final_mean_velocity"].sel(mu_g=0.5).values[1])
    with pytest.raises(ValueError, match="in-process"):
        sweep_mod.run_sweep(sw, column=column, warm_start=True, scheduler="tcp://127.0.0.1:1")


def test_dask_cluster_of_two_worker_processes_gives_the_in_process_dataset(tmp_path):
    """Batches as tasks on a local Dask cluster (two worker processes on loopback); the merged
    file equals the in-process one (same batches on one device each: bit-for-bit). The cluster
    runs in a child process, so no Dask thread outlives it inside the test session."""
    import xarray as xr

    from snowjax.io import read_dataset

    code = textwrap.dedent(f"""
        import dataclasses, jax
        jax.config.update("jax_enable_x64", True)
        from distributed import LocalCluster
        import snowjax.sweep as sweep_mod
        from tests.test_sweep import BASE, CFG, lattice_column
        column = lattice_column(CFG)
        base = dataclasses.replace(BASE, t_min=0.01, t_max=0.01, record_duration=0.01)
        sw = sweep_mod.SweepSpec((0.3, 3.0), (1.0, 0.3), (0.3,), base=base, batch_size=2)
        local = sweep_mod.run_sweep(sw, column=column, devices=jax.devices()[:1],
                                    out={str(tmp_path / "local.nc")!r})
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            remote = sweep_mod.run_sweep(sw, column=column, scheduler=cluster.scheduler_address,
                                         out={str(tmp_path / "dask.nc")!r})
        print(local.attrs["scheduler"], remote.attrs["scheduler"],
              *remote["status"].values.ravel())
        try:
            sweep_mod.run_sweep(sw, column=column, scheduler="tcp://127.0.0.1:9")
        except ValueError as e:
            print("refused:", e)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    words = out.stdout.split()
    assert words[:2] == ["in-process", "dask"]
    assert words[2:6] == ["not-steady"] * 4
    assert "cannot reach the Dask scheduler" in out.stdout.split("refused:")[1]
    a, b = read_dataset(tmp_path / "local.nc"), read_dataset(tmp_path / "dask.nc")
    xr.testing.assert_identical(a.drop_attrs(), b.drop_attrs())
    assert a["final_bond_count"].std() > 1.0  # four different members, not one copied


def test_importing_the_command_line_leaves_the_device_count_to_cpu_devices():
    """``--cpu-devices`` works only if nothing started JAX's backend before the command ran:
    importing ``snowjax`` / ``snowjax.cli`` must not (jax_md's import does, so it is lazy)."""
    code = textwrap.dedent("""
        import snowjax.cli
        from jax._src import xla_bridge
        started = bool(xla_bridge._backends)
        snowjax.cli.host_devices(2)
        import jax, snowjax.sweep
        print(started, len(jax.devices()))
    """)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=dict(env, JAX_PLATFORMS="cpu"),
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "2"]
