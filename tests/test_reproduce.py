"""The paper's qualitative facts on one quick reproduction, the table, and resuming.

One quick ``reproduce`` (module fixture) feeds every test; see :data:`snowjax.reproduce.QUICK`
for its sizes and why they are what they are.
"""

import csv
import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from snowjax import analysis as A
from snowjax import reproduce as R
from snowjax.catalogue import QUICK, with_fig7_grid, with_fig7b_duration, with_reading
from snowjax.cli import app
from snowjax.io import read_dataset
from snowjax.plot import plot_fig7

slow = pytest.mark.slow  # the tests that share the quick reproduction


# The quick-mode facts below were checked on the fp32 realization of the XLA step, and the
# fixture names it, as it names its packing seeds. On the native kernel's realization
# (2026-12-18) every one of them holds but the early-time ordering of scenarios 2 and 1
# (mean velocity 4.84 against 4.72 m/s): see that test.
QUICK_XLA = with_reading(QUICK, config={"step_kernel": "xla"})


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    summary = R.reproduce(out, mode=QUICK_XLA, progress=False, log=lambda s: None)
    return out, summary


def metrics(out, key):
    ds = read_dataset(out / f"{key}.nc")
    m = A.profile_metrics(ds["height"].values, ds["velocity"].values, ds.attrs["flow_height_m"],
                          ds["bond_fraction"].values, ds["density"].values)
    return ds, m


@slow
def test_every_job_wrote_its_files(quick):
    out, summary = quick
    assert not summary.interrupted and not summary.skipped
    keys = [j.key for j in R.jobs(R.QUICK)]
    # every job ran to the end: a quick reproduction has no failed job (a ``.failed.json``
    # would mean a run that raised, e.g. a runaway overlap)
    assert sorted(p.name for p in out.glob("*.failed.json")) == []
    for key in keys:
        assert (out / f"{key}.nc").exists(), key
    for n in range(1, 8):
        assert (out / f"scenario_{n}.png").stat().st_size > 10_000
        assert (out / f"scenario_{n}_particles.png").stat().st_size > 10_000
    assert (out / "fig7.png").exists() and (out / "fig10.png").exists()
    ds = read_dataset(out / "fig10_transition.nc")
    assert ds["profile_velocity"].dims == ("profile_time", "profile_height")
    assert ds.attrs["warm_start_from"] == "scenario_1"
    assert ds.attrs["ramp_bond_strength_end"] > ds.attrs["ramp_bond_strength_start"]


@slow
def test_table_has_one_row_per_job_and_the_columns(quick):
    out, _ = quick
    with open(out / "table.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == R.TABLE_COLUMNS
        rows = list(reader)
    assert [r["row"] for r in rows] == [j.key for j in R.jobs(R.QUICK)]
    s1 = rows[0]
    assert float(s1["slip_velocity_paper"]) == 7.0 and float(s1["surface_velocity_paper"]) == 33
    rel = float(s1["surface_velocity_rel_diff"])
    assert rel == pytest.approx((float(s1["surface_velocity_snowjax"]) - 33) / 33, rel=1e-4)
    assert s1["shape_paper"] == "Bagnold" and s1["shape_snowjax"]
    md = (out / "table.md").read_text()
    assert "| scenario_7 |" in md and "quick mode" in md.lower()


@slow
def test_scenario_1_is_sheared(quick):
    # quick mode stops before steady state, while the shear still sits low in the column, and
    # there the shape's Bagnold / two-layer split follows the rounding. This fixture's XLA step,
    # unchanged, gave Bagnold on earlier CPUs and two-layer on 2026-12-22's Zen 1 (AVX2) CPU
    # (slip 0.69, surface 6.22 m/s, y90 1.30 of 2.68 m); on that CPU the native step gave
    # Bagnold before its rows were summed in blocks and two-layer after. So the test asks for
    # a sheared profile, never a plug, a stop or an inversion; the steady shape is the full
    # reproduction's (docs/REPRODUCE.md: Bagnold on every seed).
    _, m = metrics(quick[0], "scenario_1")
    assert m.surface_velocity - m.slip_velocity > 0.5 * m.surface_velocity
    assert m.shape in ("Bagnold", "sheared", "two-layer")


@slow
def test_scenario_7_is_nearly_uniform_in_height(quick):
    ds, m = metrics(quick[0], "scenario_7")
    assert A.recording_mean_velocity(ds) > A.V_STOPPED  # a moving plug, not a stopped pile
    assert m.shape == "plug"
    assert abs(m.surface_velocity - m.slip_velocity) < 0.15 * m.surface_velocity


@slow
def test_scenario_2_bonds_its_column_and_scenario_1_does_not(quick):
    """eta_a = 10 puts F_a at a tenth of <sigma> 2 r_mean, so most contacts of scenario 2's
    column bond; eta_a = 0.1 puts it ten times above, so scenario 1 bonds almost none
    (measured 2026-12-21: 0.64 above and 0.95 below the middle of the flow against 0.0 and
    0.0004). The paper's other claim, that scenario 2 is slower, is not tested here: at this size
    the ordering depends on the realization (scenario 2's surface came out faster, 5.06 against
    4.93 m/s, after the rebuild fix of 2026-12-21; its mean velocity faster on the native step
    on 2026-12-18), and at full size the two agree within the seed spread (docs/REPRODUCE.md)."""
    _, m1 = metrics(quick[0], "scenario_1")
    _, m2 = metrics(quick[0], "scenario_2")
    assert min(m2.bond_fraction_upper, m2.bond_fraction_lower) > 0.3, m2
    assert max(m1.bond_fraction_upper, m1.bond_fraction_lower) < 0.05, m1


@slow
def test_scenario_5_slab_keeps_its_bonds_above_a_sheared_layer(quick):
    """Needs the paper's column height: on the CLI's 0.8 m quick column the slab fragments."""
    ds, m = metrics(quick[0], "scenario_5")
    bonds = ds["bond_count"].values
    assert bonds[-1] > 0.5 * bonds[0]  # most of the initial bonds survive
    assert m.bond_fraction_upper > 0.8  # the slab above the basal layer is bonded
    assert m.bond_fraction_lower < m.bond_fraction_upper
    assert m.shape == "two-layer"  # sheared basal layer under a block


@slow
def test_higher_ground_friction_is_not_faster(quick):
    """Fig 7a's bonded plug (eta_a 10, eta_f 0.1) from V_ini = 0 and 1 m/s. A block sliding on
    the slope (theta = 25 deg) has v(t) = max(V_ini + g (sin theta - mu_g cos theta) t, 0): at
    mu_g = 0.05 it gains 3.7 m/s2, at 0.5 > tan theta it never starts or slows down. At the
    middle of the quick mode's recording (t = 2.75 s) the two blocks are 10.2 (V_ini 0) and
    11.0 m/s (V_ini 1) apart. The plug rides over the bumpy ground row, which holds it back
    more than mu_g alone: measured (2026-12-15) 7.32 and 8.08 m/s at mu_g 0.05 against 0.006
    and 0.0004 m/s at 0.5 (stopped, as in the paper), 72 % of the blocks' difference.
    Required: the mu_g = 0.5 plug stopped and at least half the blocks' difference."""
    out, _ = quick
    theta, g = 25.0 * np.pi / 180.0, 9.81
    t_mid = R.QUICK.t_min + 0.5 * R.QUICK.record_duration
    assert R.QUICK.fig7_mu_g[0] == 0.05 and R.QUICK.fig7_mu_g[-1] == 0.5

    def block(mu, v_ini):
        return max(v_ini + g * (np.sin(theta) - mu * np.cos(theta)) * t_mid, 0.0)

    for v_ini in (0, 1):
        pts = []
        for mu in R.QUICK.fig7_mu_g:
            ds = read_dataset(out / f"fig7a_v{v_ini}_mug{mu:.2f}.nc")
            pts.append((mu, A.recording_mean_velocity(ds)))
        v = np.array([p[1] for p in sorted(pts)])
        assert np.all(np.diff(v) <= 0.05 * np.abs(v[:-1]) + 0.05), (v_ini, pts)
        assert v[-1] < A.V_STOPPED, (v_ini, pts)
        assert v[0] - v[-1] > 0.5 * (block(0.05, v_ini) - block(0.5, v_ini)), (v_ini, pts)


@slow
def test_resume_skips_finished_jobs(quick):
    out, first = quick
    again = R.reproduce(out, quick=True, progress=False, log=lambda s: None)
    assert again.ran == []
    assert sorted(again.skipped) == sorted(first.ran)
    # another mode's job is not "done" in this directory
    other = {j.key: j for j in R.jobs(R.FULL)}["scenario_1"]
    assert not R.job_done(out / "scenario_1.nc", other)


@slow
def test_cli_reproduce_resumes(quick):
    out, _ = quick
    res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "ran 0" in res.output and "skipped" in res.output
    # a partial invocation keeps every finished job in the table
    res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--no-progress",
                                   "--only", "fig10"])
    assert res.exit_code == 0, res.output
    assert "[2/2] fig10_transition" in res.output  # its dependency scenario_1 is included
    with open(out / "table.csv") as f:
        assert len(list(csv.DictReader(f))) == len(R.jobs(R.QUICK))
    res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--only", "s9"])
    assert res.exit_code == 2 and "unknown job or study" in res.output


@slow
def test_an_interrupted_file_is_rerun(quick, tmp_path):
    out, _ = quick
    key = f"fig7a_v0_mug{R.QUICK.fig7_mu_g[-1]:.2f}"
    job = {j.key: j for j in R.jobs(R.QUICK)}[key]
    ds = read_dataset(out / f"{key}.nc")
    ds.attrs["status"] = "interrupted"
    from snowjax.io import write_dataset

    write_dataset(ds, tmp_path / f"{key}.nc")
    assert not R.job_done(tmp_path / f"{key}.nc", job)
    assert json.loads(ds.attrs["reproduce_job"])["key"] == key


# The classifier on synthetic profiles (no simulation)

Y = np.arange(15) * 0.08
H = 1.1


@pytest.mark.parametrize("name, u, shape", [
    ("Bagnold", 2 + 10 * (1 - (1 - np.clip(Y / H, 0, 1)) ** 1.5), "Bagnold"),
    ("linear", 2 + 10 * np.clip(Y / H, 0, 1), "sheared"),
    ("two-layer", 2 + 8 * np.clip(Y / 0.4, 0, 1) + 0.3 * np.clip(Y / H, 0, 1), "two-layer"),
    ("plug", 2 + 0.1 * np.clip(Y / H, 0, 1), "plug"),
    ("stopped", 0.01 + 0.0 * Y, "stopped"),
])
def test_shape_classifier(name, u, shape):
    u = np.where(Y > 0, u, np.nan)
    got, share, y90 = A.classify_shape(Y, u, H)
    assert got == shape, (name, share, y90)
    if shape == "two-layer":
        assert 0.3 < y90 < 0.45


def test_slip_and_surface_velocity_definitions():
    u = np.where(Y > 0, 1.0 + Y * 10, np.nan)
    u[-2:] = 99.0  # saltation above the flow height is left out of the surface velocity
    m = A.profile_metrics(Y, u, 0.9)
    assert m.slip_velocity == pytest.approx(1.0 + 0.08 * 10)
    assert m.surface_velocity == pytest.approx(1.0 + 0.88 * 10)
    assert m.max_velocity == 99.0


@slow
def test_warm_start_continues_the_same_trajectory():
    """run(warm_start=...) restores the full state (positions, velocities, spins, contact and
    bond history): in float64 a run split in two equals the run in one piece to round-off,
    while dropping the contact history does not (the transition of Fig 10 relies on this)."""
    import dataclasses

    from snowjax.cli import quick_spec
    from snowjax.run import RunSpec, run
    from snowjax.state import ContactHistory

    base = quick_spec(RunSpec(eta_a=1.0, eta_f=1.0))
    base = dataclasses.replace(base, config=base.config.replace(dtype="float64"))

    def spec(t):
        return dataclasses.replace(base, t_min=t, t_max=t, record_duration=0.1, steady_window=0.3)

    first = run(spec(0.2), progress=False)  # 0.2 s + 0.1 s recording
    assert first.final_state.time == pytest.approx(0.3)
    second = run(spec(0.1), progress=False, warm_start=first.final_state)
    whole = run(spec(0.4), progress=False)
    assert second.times[0] == pytest.approx(0.4) and second.times[-1] == pytest.approx(0.5)
    assert whole.times[-1] == pytest.approx(0.5)
    m = whole.final_mobile
    np.testing.assert_allclose(second.final_position[m], whole.final_position[m], atol=1e-8)
    assert second.kinetic_energy[-1] == pytest.approx(whole.kinetic_energy[-1], rel=1e-8)
    hist = first.final_state.history
    amnesic = first.final_state._replace(
        history=ContactHistory(*(np.zeros_like(h) for h in hist)))
    other = run(spec(0.1), progress=False, warm_start=amnesic)
    assert abs(other.kinetic_energy[-1] / whole.kinetic_energy[-1] - 1) > 1e-4


def _tiny_mode():
    from snowjax.cli import quick_spec
    from snowjax.run import RunSpec

    cfg = quick_spec(RunSpec()).config.replace(dtype="float64")
    return R.Mode(name="tiny", config=cfg, t_min=0.01, t_max=0.01, record_duration=0.01,
                  steady_window=0.02, fig7_mu_g=(0.2, 0.5), decay_v_ini=(3.0, 10.0),
                  decay_duration=0.01, ramp_duration=0.01, hold_duration=0.01,
                  profile_window=0.01, record_interval=0.005)


@slow
def test_batched_fig7_jobs_equal_the_one_by_one_runs(tmp_path):
    """The six Fig 7 jobs run through 4 batch slots (two jobs join slots freed by finished ones)
    write the same files as one by one: the same series and profiles (float64, 200 steps:
    agreement to rounding; the batch sums forces in another order) and a ``reproduce_engine``
    that says which engine wrote them."""
    mode = _tiny_mode()
    quiet = dict(progress=False, log=lambda s: None, mode=mode, only=["fig7a", "fig7b"])
    batched = R.reproduce(tmp_path / "batch", batch_size=4, **quiet)
    alone = R.reproduce(tmp_path / "alone", batch_size=1, **quiet)
    keys = [j.key for j in R.jobs(mode) if j.study in R.BATCHED_STUDIES]
    assert sorted(batched.ran) == sorted(keys) == sorted(alone.ran)
    for key in keys:
        b = read_dataset(tmp_path / "batch" / f"{key}.nc")
        a = read_dataset(tmp_path / "alone" / f"{key}.nc")
        assert "rollout" in b.attrs["reproduce_engine"]
        assert "run.run" in a.attrs["reproduce_engine"]
        for name in ("mu_g", "start_v_ini", "bond_force_F_a_N", "steps", "frames"):
            assert b.attrs[name] == a.attrs[name], (key, name)
        np.testing.assert_allclose(b["time"], a["time"], rtol=0, atol=1e-12)
        for name in ("mean_velocity", "kinetic_energy", "bond_count"):
            np.testing.assert_allclose(b[name], a[name], rtol=1e-7, atol=1e-9, err_msg=key)
        np.testing.assert_allclose(b["velocity"], a["velocity"], rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(b["final_position"], a["final_position"], atol=1e-10)
    # the members differ (a batch is not one run copied): the decays start at 3 and 10 m/s
    v3 = read_dataset(tmp_path / "batch" / "fig7b_v3.nc")["mean_velocity"].values
    v10 = read_dataset(tmp_path / "batch" / "fig7b_v10.nc")["mean_velocity"].values
    assert v10[0] > 2 * v3[0]
    # resuming a batched directory redoes nothing
    again = R.reproduce(tmp_path / "batch", batch_size=4, **quiet)
    assert again.ran == [] and sorted(again.skipped) == sorted(keys)


def test_cli_reproduce_rejects_a_bad_batch_size(tmp_path):
    res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(tmp_path),
                                   "--batch-size", "0"])
    assert res.exit_code == 2 and "--batch-size must be >= 1" in res.output


def test_the_table_lists_jobs_not_run_yet(tmp_path):
    """``--only`` runs a subset; the table still has one row per job, the others 'not run'."""
    mode = _tiny_mode()
    R.reproduce(tmp_path, progress=False, log=lambda s: None, mode=mode, only=["fig7b_v3"])
    with open(tmp_path / "table.csv") as f:
        rows = {r["row"]: r for r in csv.DictReader(f)}
    assert list(rows) == [j.key for j in R.jobs(mode)]
    assert rows["fig7b_v3"]["status"] == "not-steady"
    assert rows["scenario_1"]["status"] == "not run"
    assert rows["scenario_1"]["surface_velocity_paper"] == "33"
    assert rows["scenario_1"]["surface_velocity_snowjax"] == ""
    assert "not run yet" in rows["scenario_1"]["paper_note"]


def test_fig7_marks_a_failed_member_and_breaks_its_line(tmp_path, monkeypatch):
    """A failed Fig 7a member is a cross at its mu_g, and the line does not join across it."""
    import matplotlib.figure
    import xarray as xr

    mode = _tiny_mode()
    fig7a = [j for j in R.jobs(mode) if j.study == "fig7a" and j.key.startswith("fig7a_v1_")]
    grid = [0.1, 0.2, 0.3]
    results = {f"fig7a_v1_mug{mu:.2f}": xr.Dataset(
        {"mean_velocity": ("time", [mu * 10.0])}, attrs={"mu_g": mu}) for mu in (0.1, 0.3)}
    bad = fig7a[0]._replace(key="fig7a_v1_mug0.20",
                            spec=dataclasses.replace(fig7a[0].spec, ground_friction=grid[1]))
    seen = {}
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, path, **kw: seen.setdefault("fig", self))
    plot_fig7(results, tmp_path, mode, failed=(bad,))
    ax = seen["fig"].axes[0]
    red = [ln for ln in ax.get_lines() if ln.get_color() == "r"]
    line = next(ln for ln in red if ln.get_linestyle() == "-")
    np.testing.assert_allclose(line.get_xdata(), grid)
    y = np.asarray(line.get_ydata(), float)
    assert np.isnan(y[1]) and np.allclose(y[[0, 2]], [1.0, 3.0])
    cross = next(ln for ln in red if ln.get_marker() == "x")
    np.testing.assert_allclose(cross.get_xdata(), [grid[1]])
    assert "run failed (no result)" in [t.get_text() for t in ax.get_legend().get_texts()]


def test_fig7_marks_a_failed_decay_where_it_failed(tmp_path, monkeypatch):
    """A failed Fig 7b decay has no curve: it is a cross on the time axis at the time its
    error names (t = 0 when it names none), in its start's colour, labelled with its seed."""
    import matplotlib.figure
    import xarray as xr

    mode = _tiny_mode()
    job = next(j for j in R.jobs(mode) if j.study == "fig7b")
    bad = job._replace(key=job.key + "_seed1", spec=dataclasses.replace(job.spec, seed=1))
    v = job.spec.start.v_ini
    decays = {job.key: xr.Dataset({"mean_velocity": ("time", [v, 2.0])},
                                  coords={"time": [0.0, 1.0]}, attrs={"start_v_ini": v})}
    seen = {}
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, path, **kw: seen.setdefault("fig", self))
    why = {bad.key: "failed at t = 14.21 s: runaway overlap"}
    plot_fig7(decays, tmp_path, mode, failed=(bad,), reasons=why)
    b = seen["fig"].axes[1]
    curve = next(ln for ln in b.get_lines() if ln.get_label() == f"V_ini = {v:g} m/s, seed 0")
    cross = next(ln for ln in b.get_lines() if ln.get_marker() == "x")
    assert cross.get_label() == f"V_ini = {v:g} m/s, seed 1: failed at 14.2 s (no result)"
    np.testing.assert_allclose(cross.get_xydata(), [[14.21, 0.0]])
    assert cross.get_color() == curve.get_color()
    seen.clear()  # only the failure, and no time in its error: still drawn, at t = 0
    plot_fig7({}, tmp_path, mode, failed=(bad,), reasons={bad.key: "needs x, which has no "
                                                          "result"})
    b = seen["fig"].axes[1]
    cross = next(ln for ln in b.get_lines() if ln.get_marker() == "x")
    assert cross.get_label().endswith("seed 1: failed (no result)")
    np.testing.assert_allclose(cross.get_xydata(), [[0.0, 0.0]])
    assert "Fig 7a: no results in this directory" in [t.get_text()
                                                       for t in seen["fig"].axes[0].texts]


def test_seeds_repeat_every_job_and_the_table_gives_means_and_spreads(tmp_path):
    """``seeds=3``: each job runs with packing seeds 0, 1, 2 (other packings, so other
    results); table.csv's row is their mean with the standard deviation in ``*_spread``,
    table_seeds.csv keeps the three runs, and the scenario figures are seed 0's."""
    mode = _tiny_mode()
    summary = R.reproduce(tmp_path, progress=False, log=lambda s: None, mode=mode, seeds=3,
                          only=["scenario_1", "fig7b_v3"])
    keys = [f"{k}{s}" for k in ("scenario_1", "fig7b_v3") for s in ("", "_seed1", "_seed2")]
    assert sorted(summary.ran) == sorted(keys)
    files = {k: read_dataset(tmp_path / f"{k}.nc") for k in keys}
    assert [files[f"scenario_1{s}"].attrs["seed"] for s in ("", "_seed1", "_seed2")] == [0, 1, 2]
    pos = [files[f"scenario_1{s}"]["final_position"].values for s in ("", "_seed1", "_seed2")]
    for a, b in ((0, 1), (1, 2)):  # other packings (the disk count may differ too)
        assert pos[a].shape != pos[b].shape or not np.allclose(pos[a], pos[b])
    assert not (tmp_path / "scenario_1_seed1.png").exists()
    assert (tmp_path / "scenario_1.png").exists()
    with open(tmp_path / "table_seeds.csv") as f:
        runs = {r["row"]: r for r in csv.DictReader(f)}
    assert len(runs) == 3 * len(R.jobs(mode))
    with open(tmp_path / "table.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == R.TABLE_COLUMNS
        rows = {r["row"]: r for r in reader}
    assert list(rows) == [j.key for j in R.jobs(mode)]
    for key in ("scenario_1", "fig7b_v3"):
        row = rows[key]
        assert row["n_seeds"] == "3" and row["seeds"] == "0 1 2"
        for col in ("mean_velocity_snowjax", "surface_velocity_snowjax", "bond_fraction_snowjax"):
            vals = np.array([float(runs[k][col]) for k in keys if k.startswith(key)])
            tol = 1e-5 * np.abs(vals).max()  # the CSV keeps 6 significant digits
            assert float(row[col]) == pytest.approx(vals.mean(), abs=tol)
            assert float(row[f"{col}_spread"]) == pytest.approx(vals.std(ddof=1), abs=tol)
            if "velocity" in col:
                assert vals.std() > 0, col  # the seeds differ (bonds may all be whole)
    s1 = rows["scenario_1"]
    assert float(s1["surface_velocity_rel_diff"]) == pytest.approx(
        (float(s1["surface_velocity_snowjax"]) - 33) / 33, rel=1e-4)
    assert rows["scenario_2"]["status"] == "not run" and rows["scenario_2"]["n_seeds"] == "0"
    assert "+-" in (tmp_path / "table.md").read_text()


def test_seed_rows_count_only_the_seeds_that_ran():
    jobs = [j for j in R.jobs(R.QUICK, seeds=3) if j.row == "scenario_7"]
    assert [j.key for j in jobs] == ["scenario_7", "scenario_7_seed1", "scenario_7_seed2"]
    assert [j.spec.seed for j in jobs] == [0, 1, 2]
    fig10 = [j for j in R.jobs(R.QUICK, seeds=2) if j.study == "fig10"]
    assert [j.depends for j in fig10] == ["scenario_1", "scenario_1_seed1"]
    rows = []
    for j, v, shape in zip(jobs, (2.0, 4.0, None), ("plug", "plug", None), strict=True):
        if v is None:
            rows.append(R.failed_row(j, "runaway overlap", R.QUICK))
            continue
        r = R.failed_row(j, None, R.QUICK)
        r.update(status="complete", slip_velocity_snowjax=v, shape_snowjax=shape,
                 shape_match=True)
        rows.append(r)
    (row,) = R.seed_rows(rows, jobs)
    assert row["row"] == "scenario_7" and row["n_seeds"] == 2 and row["seeds"] == "0 1"
    assert row["status"] == "complete x2, failed x1"
    assert row["slip_velocity_snowjax"] == 3.0
    assert row["slip_velocity_snowjax_spread"] == pytest.approx(np.sqrt(2.0))
    assert row["slip_velocity_rel_diff"] == pytest.approx(0.5)  # paper: a plug at ~2 m/s
    assert row["shape_snowjax"] == "plug" and row["shape_match"] is True
    with pytest.raises(ValueError, match="seeds must be an integer >= 1"):
        R.jobs(R.QUICK, seeds=0)


def test_cli_reproduce_rejects_a_bad_seed_count(tmp_path):
    res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(tmp_path),
                                   "--seeds", "0"])
    assert res.exit_code == 2 and "--seeds must be >= 1" in res.output


def test_a_job_written_before_a_config_option_existed_is_still_the_same_job():
    """A file's ``reproduce_job`` from before an option was added lacks that Config field; it
    takes its default, so the finished job is not redone (string equality redid all 27 shipped
    full-size jobs). A real difference (another seed, mu_g or key) still counts."""
    job = {j.key: j for j in R.jobs(R.QUICK)}["scenario_3"]
    rec = json.loads(R._job_json(job))
    for field in ("time_step", "bonded_dashpot", "bond_moment_factor"):
        del rec["spec"]["config"][field]
    old = json.dumps(rec)
    assert old != R._job_json(job) and R._same_job(old, job)
    for path, value in ((("spec", "seed"), 1), (("spec", "ground_friction"), 0.4),
                        (("key",), "scenario_4")):
        other = json.loads(old)
        d = other
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        assert not R._same_job(json.dumps(other), job), path
    assert not R._same_job(None, job) and not R._same_job("{not json", job)


def test_a_reading_changes_every_job_and_is_named_in_the_table(tmp_path):
    """``with_reading`` (``--set``) puts other Config and Params values into every job's spec; the
    table says which; the same directory under the default reading redoes the job (the spec
    differs), and bad settings are refused with the allowed names."""
    mode = R.with_reading(_tiny_mode(), config={"bond_formation": "after-breakage"},
                          params={"stiffness_ratio": 2.0})
    quiet = dict(progress=False, log=lambda s: None, only=["fig7b_v3"])
    R.reproduce(tmp_path, mode=mode, **quiet)
    ds = read_dataset(tmp_path / "fig7b_v3.nc")
    spec = json.loads(ds.attrs["reproduce_job"])["spec"]
    assert spec["config"]["bond_formation"] == "after-breakage"
    assert spec["params"]["stiffness_ratio"] == 2.0
    assert "bond_formation = after-breakage, stiffness_ratio = 2" in \
        (tmp_path / "table.md").read_text()
    again = R.reproduce(tmp_path, mode=_tiny_mode(), **quiet)
    assert again.ran == ["fig7b_v3"]
    assert "Reading of the paper's unstated choices: the defaults" in \
        (tmp_path / "table.md").read_text()
    for args, needle in ((["--set", "bogus=1"], "unknown setting"),
                         (["--set", "nokey"], "KEY=VALUE"),
                         (["--set", "params.bond_force=3"], "set by each job"),
                         (["--set", "bond_formation=sometimes"], "bond_formation must be one of")):
        res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(tmp_path / "x"),
                                       "--no-progress", *args])
        assert res.exit_code == 2 and needle in res.output, (args, res.output)


def test_a_fig7_grid_replaces_fig7a_frictions_and_bad_grids_are_refused(tmp_path):
    """``--fig7-mu-g`` (``with_fig7_grid``) gives one Fig 7a job per start and friction, each
    with that mu_g and the paper's expectation for it; the other studies are unchanged."""
    mode = with_fig7_grid(QUICK, (0.14, 0.12))
    fig7a = [j for j in R.jobs(mode) if j.study == "fig7a"]
    assert [j.key for j in fig7a] == ["fig7a_v0_mug0.12", "fig7a_v0_mug0.14",
                                      "fig7a_v1_mug0.12", "fig7a_v1_mug0.14"]
    assert [j.spec.ground_friction for j in fig7a] == [0.12, 0.14, 0.12, 0.14]
    assert fig7a[0].paper["shape"] == "stopped"  # V_ini = 0 above the paper's ~0.09
    assert "window" in fig7a[2].paper["note"]  # V_ini = 1 m/s inside 0.01-0.4
    others = [j.key for j in R.jobs(mode) if j.study != "fig7a"]
    assert others == [j.key for j in R.jobs(QUICK) if j.study != "fig7a"]
    for grid, needle in (("0.125", "two decimals"), ("1.5", "in [0, 1]"),
                         ("0.1,0.10", "distinct"), ("a,b", "comma-separated list")):
        res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(tmp_path / "x"),
                                       "--no-progress", "--fig7-mu-g", grid])
        assert res.exit_code == 2 and needle in res.output, (grid, res.output)


def test_a_fig7b_duration_lengthens_only_the_decays_and_bad_ones_are_refused(tmp_path):
    """``--fig7b-duration`` (``with_fig7b_duration``) sets the fixed duration of the Fig 7b
    decays before their recording; no other job changes."""
    mode = with_fig7b_duration(QUICK, 4.0)
    new, old = R.jobs(mode), R.jobs(QUICK)
    for a, b in zip(new, old, strict=True):
        if a.study == "fig7b":
            assert (a.spec.t_min, a.spec.t_max) == (4.0, 4.0) != (b.spec.t_min, b.spec.t_max)
        else:
            assert a.spec == b.spec, a.key
    for value in ("0", "-2", "inf"):
        res = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(tmp_path / "x"),
                                       "--no-progress", f"--fig7b-duration={value}"])
        assert res.exit_code == 2 and "finite number of seconds > 0" in res.output, res.output


def test_fig7_draws_every_seed_and_says_when_a_study_has_no_results(tmp_path, monkeypatch):
    """With several packing seeds, each seed's Fig 7a points are their own line (seed 0 solid),
    each decay its own curve; a study without results gets a panel that says so."""
    import matplotlib.figure
    import xarray as xr

    results = {f"fig7a_v1_mug{mu:.2f}{sfx}": xr.Dataset(
        {"mean_velocity": ("time", [mu * 10.0 + s])}, attrs={"mu_g": mu, "seed": s})
        for mu in (0.1, 0.3) for s, sfx in ((0, ""), (1, "_seed1"))}
    seen = {}
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda self, path, **kw: seen.setdefault("fig", self))
    plot_fig7(results, tmp_path, _tiny_mode())
    a, b = seen["fig"].axes
    red = {ln.get_label(): ln for ln in a.get_lines()
           if ln.get_color() == "r" and ln.get_label().startswith("V_ini")}
    assert set(red) == {"V_ini = 1 m/s, seed 0", "V_ini = 1 m/s, seed 1"}
    np.testing.assert_allclose(red["V_ini = 1 m/s, seed 1"].get_ydata(), [2.0, 4.0])
    assert red["V_ini = 1 m/s, seed 0"].get_linestyle() == "-"
    assert red["V_ini = 1 m/s, seed 1"].get_linestyle() == "--"
    assert "Fig 7b: no results in this directory" in [t.get_text() for t in b.texts]
    decays = {f"fig7b_v3{sfx}": xr.Dataset(
        {"mean_velocity": ("time", [3.0, 2.0])}, coords={"time": [0.0, 1.0]},
        attrs={"start_v_ini": 3.0, "seed": s}) for s, sfx in ((0, ""), (2, "_seed2"))}
    seen.clear()
    plot_fig7(decays, tmp_path, _tiny_mode())
    a, b = seen["fig"].axes
    assert len([ln for ln in b.get_lines() if ln.get_label().startswith("V_ini = 3")]) == 2
    assert "Fig 7a: no results in this directory" in [t.get_text() for t in a.texts]
