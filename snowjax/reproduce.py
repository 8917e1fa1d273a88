"""Reproduce the paper: scenarios 1-7, the ground-friction study (Fig 7), the transition (Fig 10).

``snowjax reproduce [--quick] --out DIR`` (or :func:`reproduce`) runs, one job per netCDF file:

* ``scenario_1`` ... ``scenario_7``: Table 2 with the start options of
  :data:`snowjax.scenarios.SCENARIOS` (initial bonding, uniform or sheared initial velocity,
  mu_g = 0.35 for scenario 7), to steady state and a recording, as ``snowjax run``;
* ``fig7a_v0_mug*`` and ``fig7a_v1_mug*``: eta_f = 0.1, eta_a = 10, steady mean velocity against
  mu_g (grid :attr:`Mode.fig7_mu_g`) with V_ini = 0 and V_ini = 1 m/s;
* ``fig7b_v3`` ... ``fig7b_v20``: the decay of V_ini = 3, 5, 10, 20 m/s at mu_g = 0.35, the
  mean velocity recorded every 0.1 s for :attr:`Mode.decay_duration`;
* ``fig10_transition``: continues ``scenario_1`` from its final state (a warm start; in full mode
  that state is steady, in quick mode it is wherever the short run ended) and ramps sigma_b, F_a
  and mu_g linearly to scenario 7's values over :attr:`Mode.ramp_duration` (20 s, the paper's;
  :class:`snowjax.params.LinearRamp`), then holds them for :attr:`Mode.hold_duration` and records.
  Maximum and mean velocity are kept every 0.1 s, and profiles through time are coarse-grained
  over windows of :attr:`Mode.profile_window` (``profile_*`` variables on ``profile_time`` x
  ``profile_height``, on a fixed grid up to 2 H).

It writes into DIR: ``<job>.nc`` for every job (the result Dataset of :mod:`snowjax.io`, plus the
final particle state as ``final_*`` variables, so figures and warm starts need nothing else),
``scenario_<n>.png`` (profiles, :func:`snowjax.plot.plot_result`) and
``scenario_<n>_particles.png`` (:func:`snowjax.plot.plot_particles`), ``fig7.png``, ``fig10.png``,
``table.csv`` and ``table.md`` (see :data:`TABLE_COLUMNS`): one row per job of the mode, with
status ``failed`` or ``not run`` (and the paper's values only) where the directory has no result
for it yet, e.g. after ``--only``.

Resuming: a job is skipped when ``<job>.nc`` exists, was written by the same job (same run
specification and study settings, stored in ``reproduce_job``) and its run finished: status
``complete`` (steady state reached and recorded) or ``not-steady`` (ran to ``t_max`` and recorded;
a rerun is deterministic and would give the same file). ``interrupted`` files, files of another
mode or spec and unreadable files are rerun. ``fig10_transition`` is rerun when ``scenario_1`` was.
Ctrl-C writes the interrupted job and stops. A run that fails (:class:`snowjax.rollout.
SimulationError`, e.g. a runaway overlap) is recorded in ``<job>.failed.json`` with its error,
shown as ``failed`` in the table, and not retried on resume (the failure is deterministic);
delete that file to retry.

Quantities of the table (computed by :func:`profile_metrics` from a velocity profile u(y) on the
coarse-graining grid y_k = 2 r_bar k, y = 0 at the ground-disk centres):

* the *flow body* is the rows with a defined velocity and 0 < y <= flow height (the flow height
  of :mod:`snowjax.coarse_grain`: where the volume fraction falls through half its body value);
* slip velocity u_b: the velocity at the lowest row of the body (y = 2 r_bar, one mean diameter
  above the ground-disk centres);
* surface velocity u_s: the velocity at the highest row of the body (the last row at or below
  the flow height, i.e. the top of the dense flow; the dilute saltation layer above it is left
  out); ``max_velocity`` is the largest value over the column, reported alongside;
* bond fraction: the density-weighted mean of the bond-fraction profile (bonded share of the
  mobile-mobile interactions) over the body; ``bond_fraction_upper`` / ``_lower``: the same above
  and below the split height y90 below;
* mean velocity: the mass-weighted mean downslope velocity of all disks averaged over the
  recording (the quantity of the paper's Fig 7).

Shape classifier (:func:`classify_shape`), from Delta = u_s - u_b, the height y90 at which u first
reaches u_b + 0.9 Delta (linear interpolation between rows) and the flow height h:

* ``stopped``: max |u| over the body < ``V_STOPPED`` = 0.1 m/s;
* ``plug``: |Delta| < ``PLUG_CONTRAST`` = 0.15 * |u_s| (nearly uniform over depth);
* ``inverted``: Delta < 0 otherwise (base faster than surface; not seen in the paper);
* ``two-layer``: y90 <= ``TWO_LAYER_SPLIT`` = 0.5 h: the upper half of the column moves as a block
  (within 10 % of the total velocity increase) over a sheared basal layer of thickness y90,
  reported as ``layer_height`` (the paper's scenario 3, 1 m; scenario 5, 0.6 m);
* ``Bagnold``: otherwise, if the lower half carries at least ``BAGNOLD_LOWER_SHARE`` = 0.55 of
  Delta (concave profile; a Bagnold profile u ~ 1 - (1 - y/h)^(3/2) gives 0.65 and y90 = 0.78 h);
* ``sheared``: otherwise (linear or convex profile; a linear one gives 0.5 and y90 = 0.9 h).

The paper's "slab" (scenario 5: sheared layer under an intact slab) is a ``two-layer`` profile by
these criteria; :data:`SHAPE_EQUIVALENT` lists which snowjax classes match each paper label.

Quick mode (``--quick``, :data:`QUICK`): a column of the paper's height on a short period,
L = 0.96 m x H = 2.5 m (about 390 disks), 2.5 s of flow and 0.5 s of recording per job, decays of
2.5 s, and a 1.5 s ramp (the paper's is 20 s) held for 0.5 s: the whole study takes about 1.5 to
3.5 minutes on 2 busy cores (measured: 100 s at load 3-4, 205 s at load 5-8). Nothing is steady
after 3 s, so its numbers are early-transient values, not comparable with the paper's; the table
still shows the difference. Why not the CLI's quick column (0.96 m x 0.8 m, 124 disks): there
(3 s) the initially bonded slab of scenario 5 fragments (bonds 124 -> 26, a Bagnold profile) and
scenario 2 runs faster than scenario 1 (mean 2.93 against 2.59 m/s). The likely reason: the eta
numbers fix the ratios to the lithostatic stress, but sigma_b = 10 <sigma> falls with H (15 kPa at
H = 0.8 m, 47 kPa at 2.5 m) while the stresses of the start (rho V_ini^2 ~ 12 kPa for 5 m/s) do
not; on 0.96 m x 1.6 m the slab already survives (57 % of its bonds after 7 s, two-layer). The
short period hardly matters: scenario 1 on 0.96 m x 2.5 m gives slip / surface velocities of
5.7 / 30.6 m/s at t = 42 s against 6.3 / 30.3 m/s on the paper's 3.2 m x 2.5 m, and 7.9 / 35.8 m/s
at 110 s (paper: 7 / 33).

Full mode (:data:`FULL`) is the paper's set-up (3.2 m x 2.5 m, 1329 disks) and times. Measured
on 2 cores shared with 2-4 other processes (``docs/REPRODUCE.md``): the seven scenarios (steady
at 36 to 100 s of flow) 98 min in all (290 to 1324 s each), the transition 10 min, the four
decays as one batch 56 min; Fig 7a (16 members) is an estimated 70 to 100 min on an idle
machine. Seen on 0.96 m x 2.5 m with seed 0: scenario 7 (an all-bonded plug at 10 m/s) failed
with a runaway overlap (> 0.9 r_min) at t = 6.0 s; with seed 1 it ran. Such a job is recorded
as failed (see Resuming), not hidden.

Scenario 2 against scenario 1 (the paper: 5-25 against 7-33 m/s): in quick mode scenario 2 is
slower because the packed column starts with most contacts bonded (F_c > F_a at rest) and these
bonds break over the first seconds; in long runs the two hardly differ (0.96 m x 2.5 m, t = 110 s:
mean 25.3 against 25.8 m/s, surface 35.1 against 35.8 m/s; 3.2 m x 2.5 m, t = 42 s: 21.7 against
22.1 m/s). With eta_f = 10 a bond carries at most sigma_b A_b = 30 to 45 N, against contact forces
of about P d ~ 750 N near the base, so the bonds cannot slow the flow much in this model.

Out of scope: the paper's 2D-versus-3D remark is not reproduced (snowjax is 2D only).

Engines. The scenarios and the transition run one at a time through :func:`snowjax.run.run`
(the transition needs scenario 1's final state). The Fig 7 jobs (:data:`BATCHED_STUDIES`) share
the packing, the rule and the times and differ only in (eta_a, eta_f, mu_g) and the start, so
they run as members of one compiled batch of ``batch_size`` slots (``--batch-size``; 1 runs them
one by one as well), fed as a work queue (:func:`snowjax.sweep.run_queue`): each member follows
``run``'s procedure on its own clock (steady test from t_min, t_max, then its own recording) and
leaves its slot to the next job when done, so a member that stops early does not wait for the
slowest. The forces are summed in another order in a batch, so trajectories agree with the
one-by-one run only to rounding, which the chaotic flow then amplifies (statistics, not
trajectories, are comparable; tested to agree over 200 steps in float64). ``reproduce_engine``
in each file says which engine wrote it. Each batched job's file is written as it finishes, so
Ctrl-C loses only the jobs still in their slots (they rerun on resume).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time as _time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .params import Config, LinearRamp, cohesion_from_eta
from .run import RunSpec, WarmStart, snapshot
from .scenarios import SCENARIOS
from .setup import Start

__all__ = [
    "Mode", "QUICK", "FULL", "Job", "jobs", "reproduce", "ProfileMetrics", "profile_metrics",
    "classify_shape", "TABLE_COLUMNS", "SHAPE_EQUIVALENT", "job_done",
]

V_STOPPED = 0.1  # m/s
PLUG_CONTRAST = 0.15
TWO_LAYER_SPLIT = 0.5
BAGNOLD_LOWER_SHARE = 0.55

SHAPE_EQUIVALENT = {
    "Bagnold": ("Bagnold",),
    "two-layer": ("two-layer",),
    "slab": ("two-layer",),
    "plug": ("plug",),
    "stopped": ("stopped",),
}

# What the paper's text says beyond PaperReport: bonds (qualitative) and heights [m].
PAPER_BONDS = {
    1: "none", 2: "many", 3: "many (permanent in the upper layer)", 4: "few",
    5: "intact slab above an unbonded 0.6 m layer", 6: "few (granules)", 7: "all bonded",
}
PAPER_LAYER_HEIGHT = {3: 1.0, 5: 0.6}  # m: "between 0 and 1 m", "a layer of about 60 cm"
PAPER_FLOW_HEIGHT = {3: 3.0}  # m: "the portion between 1 and 3 m"
# Set-up estimate: H = 2.5 m packed at 0.85 dilates to the "typical" 0.8 during the flow.
SETUP_FLOW_HEIGHT = 2.5 * 0.85 / 0.8


@dataclasses.dataclass(frozen=True)
class Mode:
    """Sizes and durations of one reproduction (times in s)."""

    name: str
    config: Config
    t_min: float
    t_max: float
    record_duration: float
    steady_window: float
    fig7_mu_g: tuple[float, ...]
    decay_v_ini: tuple[float, ...]
    decay_duration: float
    ramp_duration: float
    hold_duration: float
    profile_window: float
    record_interval: float = 0.1


FULL = Mode(
    name="full", config=Config(), t_min=10.0, t_max=150.0, record_duration=10.0,
    steady_window=10.0, fig7_mu_g=(0.0, 0.05, 0.08, 0.1, 0.2, 0.3, 0.4, 0.5),
    decay_v_ini=(3.0, 5.0, 10.0, 20.0), decay_duration=40.0, ramp_duration=20.0,
    hold_duration=20.0, profile_window=1.0,
)

QUICK = Mode(
    name="quick", config=Config(length=0.96, height=2.5), t_min=2.5, t_max=2.5,
    record_duration=0.5, steady_window=0.5, fig7_mu_g=(0.05, 0.2, 0.5),
    decay_v_ini=(3.0, 5.0, 10.0, 20.0), decay_duration=2.5, ramp_duration=1.5,
    hold_duration=0.5, profile_window=0.5,
)


class Job(NamedTuple):
    key: str  # file stem in DIR
    study: str  # "scenario" | "fig7a" | "fig7b" | "fig10"
    spec: RunSpec
    paper: dict  # the paper's values: shape, slip/surface/mean_velocity, bond_fraction, ...
    depends: str | None = None  # key of the job whose final state starts this one
    extra: dict = {}  # study settings that define the job besides the spec (JSON-able)


def _spec(mode: Mode, name: str, eta_a, eta_f, mu_g, start: Start, fixed: float | None = None):
    times = dict(t_min=mode.t_min, t_max=mode.t_max, record_duration=mode.record_duration,
                 steady_window=mode.steady_window)
    if fixed is not None:  # a fixed duration, recording after it
        times.update(t_min=fixed, t_max=fixed)
    return RunSpec(eta_a=eta_a, eta_f=eta_f, ground_friction=mu_g, start=start,
                   config=mode.config, record_interval=mode.record_interval, name=name, **times)


def jobs(mode: Mode) -> list[Job]:
    """Every job of the reproduction in run order (scenario 1 before the transition)."""
    out = []
    for n, sc in SCENARIOS.items():
        rep = sc.paper
        out.append(Job(
            f"scenario_{n}", "scenario",
            _spec(mode, f"scenario {n}", sc.eta_a, sc.eta_f, sc.ground_friction, sc.start),
            dict(shape=rep.shape, slip_velocity=rep.slip_velocity,
                 surface_velocity=rep.surface_velocity, bond_fraction=PAPER_BONDS[n],
                 flow_height=PAPER_FLOW_HEIGHT.get(n),
                 layer_height=PAPER_LAYER_HEIGHT.get(n), note=rep.note)))
    eta_a, eta_f = 10.0, 0.1
    for v_ini in (0.0, 1.0):
        for mu in mode.fig7_mu_g:
            if v_ini == 0.0:
                paper = (dict(mean_velocity=20.0, note="moves below mu_g ~ 0.09, then ~20 m/s")
                         if mu < 0.09 else dict(mean_velocity=0.0, shape="stopped",
                                                note="does not start for mu_g >= 0.09"))
            else:
                if mu > 0.4:
                    paper = dict(mean_velocity=0.0, shape="stopped", note="stops above mu_g 0.4")
                elif mu < 0.01:
                    paper = dict(mean_velocity=20.0, note="as without V_ini below mu_g 0.01")
                else:
                    paper = dict(note="slow plug window 0.01 <= mu_g <= 0.4 (values not in text)")
            out.append(Job(
                f"fig7a_v{v_ini:g}_mug{mu:.2f}", "fig7a",
                _spec(mode, f"fig7a V_ini={v_ini:g} mu_g={mu:.2f}", eta_a, eta_f, mu,
                      Start(v_ini=v_ini)), paper))
    for v_ini in mode.decay_v_ini:
        out.append(Job(
            f"fig7b_v{v_ini:g}", "fig7b",
            _spec(mode, f"fig7b V_ini={v_ini:g} mu_g=0.35", eta_a, eta_f, 0.35, Start(v_ini=v_ini),
                  fixed=mode.decay_duration),
            dict(mean_velocity=2.0, shape="plug", note="decays to ~2 m/s (Fig 7b)")))
    s7 = SCENARIOS[7]
    ramp = mode.ramp_duration
    out.append(Job(
        "fig10_transition", "fig10",
        _spec(mode, "fig10 transition (scenario 1 -> 7)", s7.eta_a, s7.eta_f,
              s7.ground_friction, Start(), fixed=ramp + mode.hold_duration),
        dict(shape="plug", slip_velocity=2.0, surface_velocity=2.0, mean_velocity=2.0,
             bond_fraction=PAPER_BONDS[7],
             note="ends at scenario 7's parameters: plug ~2 m/s (paper compares Fig 10b with "
                  "the field data; its DEM curves are not given in the text)"),
        depends="scenario_1",
        extra=dict(ramp_duration=ramp, hold_duration=mode.hold_duration,
                   profile_window=mode.profile_window, ramped=["bond_strength", "bond_force",
                                                           "ground_friction"])))
    return out


# ---------------------------------------------------------------------------------------------
# Profile metrics and the shape classifier


class ProfileMetrics(NamedTuple):
    slip_velocity: float  # m/s
    surface_velocity: float  # m/s
    max_velocity: float  # m/s
    lower_half_share: float  # (u(h/2) - u_b) / Delta
    layer_height: float  # y90 [m]
    shape: str
    bond_fraction: float
    bond_fraction_upper: float
    bond_fraction_lower: float
    flow_height: float  # m


def _body(height, velocity, flow_height):
    y = np.asarray(height, float)
    u = np.asarray(velocity, float)
    ok = np.isfinite(u) & (y > 0)
    if np.isfinite(flow_height):
        inside = ok & (y <= flow_height + 1e-9)
        if inside.sum() >= 2:
            ok = inside
    return ok


def classify_shape(height, velocity, flow_height) -> tuple[str, float, float]:
    """(shape, lower-half share, y90 [m]) of a velocity profile; criteria in the module docs."""
    ok = _body(height, velocity, flow_height)
    y, u = np.asarray(height, float)[ok], np.asarray(velocity, float)[ok]
    if y.size < 3:
        return "undefined", math.nan, math.nan
    h = float(flow_height) if np.isfinite(flow_height) else float(y[-1])
    u_b, u_s = float(u[0]), float(u[-1])
    delta = u_s - u_b
    if np.max(np.abs(u)) < V_STOPPED:
        return "stopped", math.nan, math.nan
    k = int(np.argmax(u >= u_b + 0.9 * delta)) if delta > 0 else 0
    if k > 0:
        y90 = float(y[k - 1] + (y[k] - y[k - 1]) * (u_b + 0.9 * delta - u[k - 1])
                    / (u[k] - u[k - 1]))
    else:
        y90 = float(y[0])
    share = float((np.interp(0.5 * h, y, u) - u_b) / delta) if delta != 0 else math.nan
    if abs(delta) < PLUG_CONTRAST * abs(u_s):
        return "plug", share, y90
    if delta < 0:
        return "inverted", share, y90
    if y90 <= TWO_LAYER_SPLIT * h:
        return "two-layer", share, y90
    return ("Bagnold" if share >= BAGNOLD_LOWER_SHARE else "sheared"), share, y90


def _weighted(values, weights, sel):
    v, w = np.asarray(values, float), np.asarray(weights, float)
    m = sel & np.isfinite(v) & np.isfinite(w)
    return float(np.sum(v[m] * w[m]) / np.sum(w[m])) if np.sum(w[m]) > 0 else math.nan


def profile_metrics(height, velocity, flow_height, bond_fraction=None,
                    density=None) -> ProfileMetrics:
    """Slip and surface velocity, shape, bond fractions and heights of one profile."""
    y = np.asarray(height, float)
    u = np.asarray(velocity, float)
    ok = _body(y, u, flow_height)
    shape, share, y90 = classify_shape(y, u, flow_height)
    if not ok.any():
        return ProfileMetrics(*([math.nan] * 5), shape, math.nan, math.nan, math.nan,
                              float(flow_height))
    ub, us = float(u[ok][0]), float(u[ok][-1])
    bf = bfu = bfl = math.nan
    if bond_fraction is not None:
        w = np.ones_like(y) if density is None else np.asarray(density, float)
        split = y90 if np.isfinite(y90) else 0.5 * float(np.nanmax(y[ok]))
        bf = _weighted(bond_fraction, w, ok)
        bfu = _weighted(bond_fraction, w, ok & (y > split))
        bfl = _weighted(bond_fraction, w, ok & (y <= split))
    layer = y90 if shape == "two-layer" else math.nan
    return ProfileMetrics(ub, us, float(np.nanmax(u[np.isfinite(u)])), share, layer, shape, bf,
                          bfu, bfl, float(flow_height))


# ---------------------------------------------------------------------------------------------
# Files: extra variables, resume test, warm starts


def _job_json(job: Job) -> str:
    from .io import spec_to_json

    return json.dumps({"key": job.key, "study": job.study, "spec": json.loads(spec_to_json(
        job.spec)), "depends": job.depends, "extra": job.extra}, sort_keys=True)


def _failure(out: Path, job: Job) -> str | None:
    """The recorded error of a failed run of exactly ``job``, if any."""
    path = out / f"{job.key}.failed.json"
    if not path.exists():
        return None
    try:
        rec = json.loads(path.read_text())
    except ValueError:
        return None
    return rec["error"] if rec.get("job") == _job_json(job) else None


def job_done(path: Path, job: Job) -> bool:
    """Whether ``path`` holds a finished result of exactly ``job`` (see module docs)."""
    from .io import read_dataset

    if not path.exists():
        return False
    try:
        ds = read_dataset(path)
    except Exception:  # noqa: BLE001 - an unreadable file is simply redone
        return False
    return (ds.attrs.get("reproduce_job") == _job_json(job)
            and ds.attrs.get("status") in ("complete", "not-steady"))


class _ProfileRecorder:
    """``on_chunk`` callback: a snapshot every chunk, a profile every ``window`` frames.

    The profiles use the paper's averaging (:func:`snowjax.run.coarse_grain_frames`) on one fixed
    grid up to ``2 H`` (a grid that followed the flow top would recompile for every window).
    """

    def __init__(self, window: int, config: Config):
        import jax

        from . import coarse_grain as cg

        self.window = max(1, int(window))
        self.frames: list = []
        self.times: list = []
        self.profiles: list = []  # (t_mid, profiles)
        self.grid = cg.default_grid(2.0 * config.height, config.r_mean)
        self._snap = jax.jit(snapshot, static_argnames=("config",))

    def __call__(self, ev):
        import jax
        import jax.numpy as jnp

        from . import coarse_grain as cg

        self.frames.append(self._snap(ev.state, ev.system, ev.params, config=ev.config,
                                      rule=ev.rule))
        self.times.append(float(ev.observation.time))
        if len(self.frames) == self.window:
            stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *self.frames)
            y, dx, h = self.grid
            pr = cg.profiles(stacked, ev.config.length, y, dx, h)
            self.profiles.append((float(np.mean(self.times)), {
                "velocity": np.asarray(pr.velocity_x, float),
                "velocity_std": np.asarray(pr.velocity_x_std, float),
                "bond_fraction": np.asarray(pr.bond_fraction, float),
                "volume_fraction": np.asarray(pr.volume_fraction, float),
                "flow_height": float(pr.flow_height)}))
            self.frames, self.times = [], []

    def add_to(self, ds):
        if not self.profiles:
            return ds
        heights = np.asarray(self.grid[0], float)

        def stack(name):
            return np.stack([p[name] for _, p in self.profiles])

        ds = ds.assign_coords(
            profile_time=("profile_time", np.array([t for t, _ in self.profiles]),
                          {"units": "s", "long_name": "centre of the profile's averaging window"}),
            profile_height=("profile_height", heights,
                            {"units": "m", "long_name": "height above the ground-disk centres"}))
        for name, units in (("velocity", "m s-1"), ("velocity_std", "m s-1"),
                            ("bond_fraction", "1"), ("volume_fraction", "1")):
            ds[f"profile_{name}"] = (("profile_time", "profile_height"), stack(name), {
                "units": units, "long_name": f"{name} profile through time"})
        ds["profile_flow_height"] = ("profile_time",
                                     np.array([p["flow_height"] for _, p in self.profiles]),
                                     {"units": "m", "long_name": "flow height through time"})
        return ds


def _run_job(job: Job, out: Path, progress: bool, mode: Mode):
    """Run one job and write its file; returns (dataset, interrupted)."""
    from .io import (
        add_final_state,
        read_dataset,
        result_to_dataset,
        warm_start_from_dataset,
        write_dataset,
    )
    from .run import run

    kwargs: dict[str, Any] = {}
    recorder = None
    if job.depends is not None:
        src = read_dataset(out / f"{job.depends}.nc")
        ws = warm_start_from_dataset(src)
        sigma_ref = float(src.attrs["sigma_ref_Pa"])
        start = _params_from_attrs(src)
        f_a, s_b = cohesion_from_eta(job.spec.eta_a, job.spec.eta_f, sigma_ref,
                                     job.spec.config.r_mean)
        end = start._replace(bond_force=f_a, bond_strength=s_b,
                             ground_friction=job.spec.ground_friction)
        kwargs["warm_start"] = ws
        kwargs["schedule"] = LinearRamp(start, end, ws.time, ws.time + job.extra["ramp_duration"])
        window = int(round(job.extra["profile_window"] / job.spec.record_interval))
        recorder = _ProfileRecorder(window, job.spec.config)
        kwargs["on_chunk"] = recorder
    result = run(job.spec, progress=progress, **kwargs)
    ds = result_to_dataset(result)
    ds = add_final_state(ds, result.final_state, result.final_mobile)
    ds.attrs["reproduce_job"] = _job_json(job)
    ds.attrs["reproduce_mode"] = mode.name
    ds.attrs["reproduce_study"] = job.study
    ds.attrs["reproduce_engine"] = "snowjax.run.run (one job at a time)"
    if recorder is not None:
        ds = recorder.add_to(ds)
        sch = kwargs["schedule"]
        ds.attrs["warm_start_from"] = job.depends
        ds.attrs["ramp_t0_s"], ds.attrs["ramp_t1_s"] = float(sch.t0), float(sch.t1)
        for name in job.extra["ramped"]:
            ds.attrs[f"ramp_{name}_start"] = float(getattr(sch.start, name))
            ds.attrs[f"ramp_{name}_end"] = float(getattr(sch.end, name))
    write_dataset(ds, out / f"{job.key}.nc")
    return read_dataset(out / f"{job.key}.nc"), result.status == "interrupted"


# ---------------------------------------------------------------------------------------------
# Batched jobs: members that share a shape run as one compiled batch (snowjax.sweep)

BATCHED_STUDIES = ("fig7a", "fig7b")


def _group_key(job: Job) -> str:
    """Jobs with the same key share everything but (eta_a, eta_f, mu_g) and the start, so they
    can run as members of one :class:`snowjax.sweep.BatchEngine` batch."""
    from .io import spec_to_json

    shared = dataclasses.replace(job.spec, eta_a=1.0, eta_f=1.0, ground_friction=0.5,
                                 start=Start(), name="")
    return spec_to_json(shared)


def _member_start(engine, start: Start):
    """The initial State of one member (its own initial velocity and bonding)."""
    from .setup import bond_all_contacts, initial_velocity

    col, cfg = engine.column, engine.config
    vel = initial_velocity(col.position, np.asarray(engine.system.mobile), start, cfg)
    # the engine's own list: every member must share its static PyTree metadata to be stacked
    st = engine.sim.init_fn(col.position, vel, neighbors=engine.start.neighbors)
    if start.bonded:
        st = bond_all_contacts(st, engine.system, cfg.length)
    return st


def _member_result(job: Job, engine, params, m: int, res: dict, wall: float):
    """A :class:`snowjax.run.RunResult` for member ``m`` of a finished batch."""
    from .run import RunResult

    st = res["state"]
    system = engine.system
    p = type(params)(*(float(np.ravel(v)[m]) for v in params))
    series = np.asarray(res["series"], float)
    pairs = np.asarray(st.pairs)
    return RunResult(
        spec=job.spec, sigma_ref=float(engine.sigma_ref), params=p,
        times=np.asarray(res["times"], float), kinetic_energy=series[:, 0],
        mean_velocity=series[:, 1], max_velocity=series[:, 2], bonds=series[:, 3],
        contacts=series[:, 4], profiles=res.get("profiles"), status=res["status"],
        steady_time=res["steady_time"], steady_drift=res["steady_drift"], wall_time=wall,
        steps=res["steps"], n_mobile=engine.column.n_mobile,
        packing_volume_fraction=engine.column.packing_volume_fraction,
        final_position=np.asarray(st.position), final_radius=np.asarray(system.radius),
        final_mobile=np.asarray(system.mobile), final_pairs=pairs,
        final_bond=np.asarray(st.pair_history.bond), reallocations=engine.reallocations,
        frames=int(res["frames"]),
        final_state=WarmStart.of(st, system.radius))


def _run_batched(group: list[Job], out: Path, mode: Mode, progress: bool, slots: int,
                 devices=None, emit=None):
    """Run ``group`` (jobs of one :func:`_group_key`) through ``slots`` batch slots as a work
    queue (:func:`snowjax.sweep.run_queue`); ``emit(job, dataset or None, error or None)`` is
    called as each member finishes, after its file is written. A member that fails (its error
    bits set) does not stop the others."""
    from .io import add_final_state, read_dataset, result_to_dataset, write_dataset
    from .run import _engine
    from .sweep import BatchEngine, run_queue

    spec = group[0].spec
    column = _engine(spec.config, int(spec.seed), spec.rule, float(spec.width)).column
    engine = BatchEngine(column, spec, devices=devices)
    values = np.array([[j.spec.eta_a, j.spec.eta_f, j.spec.ground_friction] for j in group])
    params = engine.params(values[:, 0], values[:, 1], values[:, 2])
    starts = [_member_start(engine, j.spec.start) for j in group]
    bar = tick = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(group), unit="job", desc="batched jobs")

        def tick(done, total, t):
            bar.n = done
            bar.set_postfix_str(f"latest member at t={t:.1f} s")

    def on_result(k, res):
        job = group[k]
        if res["error_code"]:
            emit(job, None, res["status"])
            return
        result = _member_result(job, engine, params, k, res, res["wall_time"])
        ds = result_to_dataset(result)
        ds = add_final_state(ds, result.final_state, result.final_mobile)
        ds.attrs["reproduce_job"] = _job_json(job)
        ds.attrs["reproduce_mode"] = mode.name
        ds.attrs["reproduce_study"] = job.study
        ds.attrs["reproduce_engine"] = (
            f"snowjax.sweep.run_queue (BatchEngine), {min(slots, len(group))} slots for "
            f"{len(group)} jobs on {len(engine.devices)} device(s); wall_time_s is the job's "
            "share of the batch while it held a slot")
        write_dataset(ds, out / f"{job.key}.nc")
        emit(job, read_dataset(out / f"{job.key}.nc"), None)

    try:
        run_queue(engine, values, starts, slots=slots, progress=tick, on_result=on_result)
    finally:
        if bar is not None:
            bar.close()


def _params_from_attrs(ds):
    from .params import Params

    return Params(**{k: float(ds.attrs[f"param_{k}"]) for k in Params._fields})


# ---------------------------------------------------------------------------------------------
# Table

TABLE_COLUMNS = [
    "row", "study", "mode", "status", "n_disks", "simulated_time_s",
    "slip_velocity_paper", "slip_velocity_snowjax", "slip_velocity_rel_diff",
    "surface_velocity_paper", "surface_velocity_snowjax", "surface_velocity_rel_diff",
    "max_velocity_snowjax",
    "mean_velocity_paper", "mean_velocity_snowjax", "mean_velocity_rel_diff",
    "shape_paper", "shape_snowjax", "shape_match", "lower_half_shear_share",
    "bond_fraction_paper", "bond_fraction_snowjax", "bond_fraction_upper_snowjax",
    "bond_fraction_lower_snowjax",
    "flow_height_paper", "flow_height_snowjax", "flow_height_rel_diff",
    "layer_height_paper", "layer_height_snowjax", "layer_height_rel_diff",
    "paper_note",
]


def _rel(snow, paper):
    if paper is None or not isinstance(paper, (int, float)) or snow is None:
        return math.nan
    if not (np.isfinite(snow) and paper != 0):
        return math.nan
    return (snow - paper) / abs(paper)


def recording_mean_velocity(ds) -> float:
    """Mean of the mean-velocity series over the recording (the last ``frames`` entries)."""
    v = ds["mean_velocity"].values
    n = int(ds.attrs.get("frames", 0)) or v.size
    return float(np.mean(v[-n:])) if v.size else math.nan


def table_row(job: Job, ds, mode: Mode) -> dict:
    m = profile_metrics(ds["height"].values, ds["velocity"].values,
                        float(ds.attrs.get("flow_height_m", math.nan)),
                        ds["bond_fraction"].values, ds["density"].values) \
        if "velocity" in ds else None
    p = job.paper
    row = {c: "" for c in TABLE_COLUMNS}
    row.update(row=job.key, study=job.study, mode=mode.name, status=ds.attrs.get("status", ""),
               n_disks=int(ds.attrs.get("n_flowing_disks", 0)),
               simulated_time_s=float(ds["time"].values[-1]) if ds["time"].size else math.nan,
               paper_note=p.get("note", ""))
    vm = recording_mean_velocity(ds)
    vals = dict(mean_velocity=vm)
    if m is not None:
        vals.update(slip_velocity=m.slip_velocity, surface_velocity=m.surface_velocity,
                    flow_height=m.flow_height, layer_height=m.layer_height)
        row.update(max_velocity_snowjax=m.max_velocity, shape_snowjax=m.shape,
                   lower_half_shear_share=m.lower_half_share,
                   bond_fraction_snowjax=m.bond_fraction,
                   bond_fraction_upper_snowjax=m.bond_fraction_upper,
                   bond_fraction_lower_snowjax=m.bond_fraction_lower)
        if p.get("shape"):
            row["shape_match"] = m.shape in SHAPE_EQUIVALENT.get(p["shape"], (p["shape"],))
    if vm < V_STOPPED and (m is None or m.shape in ("stopped", "undefined")):
        row["shape_snowjax"] = "stopped"
        if p.get("shape"):
            row["shape_match"] = "stopped" in SHAPE_EQUIVALENT.get(p["shape"], (p["shape"],))
    for q in ("slip_velocity", "surface_velocity", "mean_velocity", "flow_height",
              "layer_height"):
        pv = p.get(q)
        row[f"{q}_paper"] = "" if pv is None else pv
        sv = vals.get(q)
        row[f"{q}_snowjax"] = "" if sv is None else sv
        row[f"{q}_rel_diff"] = _rel(sv, pv)
    row["shape_paper"] = p.get("shape", "")
    row["bond_fraction_paper"] = p.get("bond_fraction", "")
    return row


def failed_row(job: Job, error: str | None, mode: Mode) -> dict:
    """The paper's values of a job that failed (``error``) or was not run (None)."""
    row = {c: "" for c in TABLE_COLUMNS}
    p = job.paper
    tail = "not run yet" if error is None else f"snowjax run failed: {error}"
    row.update(row=job.key, study=job.study, mode=mode.name,
               status="not run" if error is None else "failed",
               shape_paper=p.get("shape", ""), bond_fraction_paper=p.get("bond_fraction", ""),
               paper_note=f"{p.get('note', '')} [{tail}]")
    for q in ("slip_velocity", "surface_velocity", "mean_velocity", "flow_height",
              "layer_height"):
        row[f"{q}_paper"] = "" if p.get(q) is None else p[q]
    return row


def _fmt(v, digits=3):
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def write_table(rows: list[dict], out: Path, mode: Mode, wall_time: float,
                sim_wall: float = math.nan) -> tuple[Path, Path]:
    csv_path, md_path = out / "table.csv", out / "table.md"
    tmp = csv_path.with_name("table.csv.part")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=TABLE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v, 6) for k, v in r.items()})
    tmp.replace(csv_path)

    def trio(r, q):
        a, b, c = (_fmt(r[f"{q}_paper"]), _fmt(r[f"{q}_snowjax"]), _fmt(r[f"{q}_rel_diff"], 2))
        if not (a or b):
            return ""
        return f"{a or '-'} / {b or '-'}" + (f" ({float(c):+.0%})" if c else "")

    cfg = mode.config
    lines = [
        f"# snowjax reproduction of Ligneau, Sovilla & Gaume ({mode.name} mode)", "",
        f"Column {cfg.length} m x {cfg.height} m (paper: 3.2 m x 2.5 m). Wall time: "
        f"{wall_time:.0f} s for the last invocation, {sim_wall:.0f} s summed over the runs in "
        "the files. Each cell: paper / snowjax (relative difference); '-' where the paper "
        "gives no number. Velocities in m/s, heights in m. The paper reports one flow height "
        f"(scenario 3, ~3 m); its set-up suggests about {SETUP_FLOW_HEIGHT:.2f} m (2.5 m packed "
        "at 0.85, 'typically 0.8' in the flow). Definitions and the shape criteria: "
        "`snowjax/reproduce.py`.", "",
    ]
    if mode.name == "quick":
        lines += ["**Quick mode**: a small column and a few seconds of flow; the numbers are not "
                  "comparable with the paper's full-size values (only qualitative facts are "
                  "tested).", ""]
    lines += ["| row | status | slip velocity | surface velocity | mean velocity | shape | "
              "bond fraction | flow height | basal layer |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        shape = f"{r['shape_paper'] or '-'} / {r['shape_snowjax'] or '-'}"
        bonds = f"{r['bond_fraction_paper'] or '-'} / {_fmt(r['bond_fraction_snowjax'], 2) or '-'}"
        lines.append(f"| {r['row']} | {r['status']} | {trio(r, 'slip_velocity')} | "
                     f"{trio(r, 'surface_velocity')} | {trio(r, 'mean_velocity')} | {shape} | "
                     f"{bonds} | {trio(r, 'flow_height')} | {trio(r, 'layer_height')} |")
    lines += ["", "Paper notes:", ""]
    lines += [f"- {r['row']}: {r['paper_note']}" for r in rows if r["paper_note"]]
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


# ---------------------------------------------------------------------------------------------
# Figures


def _figures(job: Job, ds, out: Path):
    from .plot import plot_particles, plot_result

    n = int(job.key.split("_")[1])
    plot_result(ds, out / f"{job.key}.png", paper=SCENARIOS[n].paper,
                title=f"{job.key} ({ds.attrs.get('status')}, {ds.attrs.get('reproduce_mode')})")
    plot_particles(ds["final_position"].values, ds["final_radius"].values,
                   ds["final_mobile"].values.astype(bool), ds["final_pairs"].values,
                   ds["final_bond"].values, float(ds.attrs["config_length"]),
                   out / f"{job.key}_particles.png", velocity=ds["final_velocity"].values,
                   title=job.key)


def plot_fig7(results: dict, out: Path, mode: Mode, failed: tuple = ()) -> Path:
    """Fig 7 analogue. ``failed``: the Fig 7a Jobs that failed; each is drawn as a cross on the
    axis at its mu_g, and the line is broken there instead of joining its neighbours."""
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    marked = False
    for v_ini, color in ((0.0, "k"), (1.0, "r")):
        pts = sorted((ds.attrs["mu_g"], recording_mean_velocity(ds))
                     for key, ds in results.items() if key.startswith(f"fig7a_v{v_ini:g}_"))
        bad = sorted(j.spec.ground_friction for j in failed
                     if j.key.startswith(f"fig7a_v{v_ini:g}_"))
        pts = sorted(pts + [(mu, np.nan) for mu in bad])  # NaN breaks the line
        if pts:
            a.plot(*zip(*pts, strict=True), "o-", color=color, label=f"V_ini = {v_ini:g} m/s")
        if bad:
            a.plot(bad, np.zeros(len(bad)), "x", color=color, ms=9, mew=2, clip_on=False,
                   label=None if marked else "run failed (no result)")
            marked = True
    a.axvline(0.09, color="k", ls=":", label="paper: starts below mu_g 0.09 (V_ini = 0)")
    a.axvline(0.4, color="r", ls=":", label="paper: stops above mu_g 0.4 (V_ini = 1)")
    a.set_xlabel("ground friction mu_g")
    a.set_ylabel("mean velocity over the recording [m/s]")
    a.legend(fontsize=7)
    decays = sorted((ds.attrs["start_v_ini"], ds) for key, ds in results.items()
                    if key.startswith("fig7b_"))
    for v_ini, ds in decays:
        b.plot(ds["time"], ds["mean_velocity"], label=f"V_ini = {v_ini:g} m/s")
    b.axhline(2.0, color="k", ls=":", label="paper: all decay to ~2 m/s")
    b.set_xlabel("time [s]")
    b.set_ylabel("mean velocity [m/s]")
    b.legend(fontsize=7)
    fig.suptitle(f"Fig 7 analogue (eta_f = 0.1, eta_a = 10; {mode.name} mode)")
    path = out / "fig7.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_fig10(ds, before, out: Path, mode: Mode) -> Path:
    import matplotlib.pyplot as plt

    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9, 10), constrained_layout=True, sharex=True)
    if "profile_velocity" in ds:
        t, y = ds["profile_time"].values, ds["profile_height"].values
        mesh = a.pcolormesh(t, y, ds["profile_velocity"].values.T, shading="nearest")
        fig.colorbar(mesh, ax=a, label="u_x [m/s]")
        a.plot(t, ds["profile_flow_height"], "w--", lw=1, label="flow height")
        a.legend(fontsize=7)
    a.set_ylabel("height [m]")
    for src, lab in ((before, "scenario 1"), (ds, "transition")):
        if src is None:
            continue
        b.plot(src["time"], src["max_velocity"], color="darkred", lw=1,
               label=f"max ({lab})" if lab == "transition" else None)
        b.plot(src["time"], src["mean_velocity"], color="red", lw=1,
               label=f"mean ({lab})" if lab == "transition" else None)
    b.set_ylabel("velocity [m/s]")
    b.legend(fontsize=7)
    t0, t1 = ds.attrs["ramp_t0_s"], ds.attrs["ramp_t1_s"]
    tt = ds["time"].values
    if before is not None:
        tt = np.concatenate([before["time"].values, tt])
    s = np.clip((tt - t0) / (t1 - t0), 0, 1)
    sig = ds.attrs["sigma_ref_Pa"]
    r_mean = 0.5 * (ds.attrs["config_r_min"] + ds.attrs["config_r_max"])

    def lin(name):
        return ds.attrs[f"ramp_{name}_start"] + s * (ds.attrs[f"ramp_{name}_end"]
                                                     - ds.attrs[f"ramp_{name}_start"])

    c.semilogy(tt, sig / lin("bond_strength"), label="eta_f = <sigma> / sigma_b")
    c.semilogy(tt, sig * 2 * r_mean / lin("bond_force"), label="eta_a = <sigma> A / F_a")
    c2 = c.twinx()
    c2.plot(tt, lin("ground_friction"), "g-", label="mu_g")
    c2.set_ylabel("mu_g", color="g")
    c.set_xlabel("time [s]")
    c.legend(fontsize=7, loc="center left")
    for ax in (a, b, c):
        ax.axvspan(t0, t1, color="0.9", zorder=-1)
    fig.suptitle(f"Fig 10 analogue: scenario 1 -> 7 ramp over {t1 - t0:g} s ({mode.name} mode)")
    path = out / "fig10.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Driver


class Summary(NamedTuple):
    out: Path
    ran: list[str]
    skipped: list[str]
    rows: list[dict]
    wall_time: float
    interrupted: bool


def reproduce(out, quick: bool = False, only: list[str] | None = None, progress: bool = True,
              mode: Mode | None = None, log: Callable[[str], None] = print,
              batch_size: int = 8, devices=None) -> Summary:
    """Run (or resume) the reproduction into directory ``out``; see the module docstring.

    ``only``: job keys or study names ("scenario", "fig7a", "fig7b", "fig10") to restrict to;
    a dependency (scenario_1 for the transition) is added. ``mode`` overrides quick/full.
    ``batch_size``: members per batch for the studies of :data:`BATCHED_STUDIES` (1: every job
    alone through :func:`snowjax.run.run`); ``devices``: JAX devices the batches are split over
    (default: all local devices).
    """
    from .io import read_dataset

    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    wall0 = _time.perf_counter()
    mode = mode or (QUICK if quick else FULL)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo = jobs(mode)
    if only:
        known = {j.key for j in todo} | {j.study for j in todo}
        unknown = sorted(set(only) - known)
        if unknown:
            raise ValueError(f"unknown job or study {unknown}; allowed: {sorted(known)}")
        keep = {j.key for j in todo if j.key in only or j.study in only}
        keep |= {j.depends for j in todo if j.key in keep and j.depends}
        todo = [j for j in todo if j.key in keep]
    from .rollout import SimulationError

    ran, skipped, results, failed = [], [], {}, {}
    interrupted = False
    handled: set[str] = set()
    index = {j.key: k for k, j in enumerate(todo, 1)}

    def tag(job):
        return f"[{index[job.key]}/{len(todo)}] {job.key}"

    def pending(job) -> bool:
        """False (and the job's outcome recorded) when it needs no run now."""
        path = out / f"{job.key}.nc"
        stale = job.depends is not None and job.depends in ran
        if not stale and job_done(path, job):
            skipped.append(job.key)
            results[job.key] = read_dataset(path)
            log(f"{tag(job)}: done already ({results[job.key].attrs['status']}), skipped")
            return False
        err = None if stale else _failure(out, job)
        if err is not None:
            skipped.append(job.key)
            failed[job.key] = err
            log(f"{tag(job)}: failed in an earlier run ({err}), skipped")
            return False
        if job.depends is not None and job.depends not in results:
            failed[job.key] = f"needs {job.depends}, which has no result"
            log(f"{tag(job)}: {failed[job.key]}, skipped")
            return False
        return True

    def record_failure(job, error: str):
        failed[job.key] = error
        ran.append(job.key)
        (out / f"{job.key}.failed.json").write_text(json.dumps(
            {"job": _job_json(job), "error": error}))
        log(f"{tag(job)}: FAILED: {error}")

    def record_success(job, ds, wall):
        (out / f"{job.key}.failed.json").unlink(missing_ok=True)
        results[job.key] = ds
        ran.append(job.key)
        log(f"{tag(job)}: {ds.attrs['status']} in {wall:.1f} s wall, wrote "
            f"{out / f'{job.key}.nc'}")

    for job in todo:
        if job.key in handled:
            continue
        handled.add(job.key)
        if batch_size > 1 and job.study in BATCHED_STUDIES and job.depends is None:
            # this job and every later pending job of its shape, in batches of batch_size
            key = _group_key(job)
            group = [j for j in todo if (j.key == job.key or j.key not in handled)
                     and j.study in BATCHED_STUDIES and j.depends is None
                     and _group_key(j) == key]
            handled.update(j.key for j in group)
            group = [j for j in group if pending(j)]
            try:
                if group:
                    log(f"{len(group)} jobs in {min(batch_size, len(group))} batch slots: "
                        + ", ".join(j.key for j in group))

                    def emit(j, ds, err):
                        if err is not None:
                            record_failure(j, err)
                        else:
                            record_success(j, ds, float(ds.attrs["wall_time_s"]))

                    _run_batched(group, out, mode, progress, batch_size, devices, emit)
            except KeyboardInterrupt:
                interrupted = True
                log("interrupted: the batched jobs that had finished are written; the others "
                    "rerun on resume; stopping")
                break
            continue
        if not pending(job):
            continue
        log(f"{tag(job)}: running ({job.spec.name})")
        t0 = _time.perf_counter()
        try:
            ds, interrupted = _run_job(job, out, progress, mode)
        except SimulationError as e:
            record_failure(job, str(e))
            continue
        record_success(job, ds, _time.perf_counter() - t0)
        if interrupted:
            log("interrupted: stopping; run again to resume")
            break
    # finished jobs outside ``only`` still belong in the table and the study figures
    everything = jobs(mode)
    for job in everything:
        path = out / f"{job.key}.nc"
        if job.key not in results and job.key not in failed:
            if job_done(path, job):
                results[job.key] = read_dataset(path)
            elif _failure(out, job) is not None:
                failed[job.key] = _failure(out, job)
    # figures: for jobs run now, or whose picture is missing
    for job in todo:
        ds = results.get(job.key)
        if ds is None or job.study != "scenario":
            continue
        if job.key in ran or not (out / f"{job.key}_particles.png").exists():
            _figures(job, ds, out)
    if any(k.startswith("fig7") for k in results) and (
            any(k.startswith("fig7") for k in ran) or not (out / "fig7.png").exists()):
        plot_fig7(results, out, mode,
                  failed=tuple(j for j in todo if j.key in failed and j.study == "fig7a"))
    if "fig10_transition" in results and ("fig10_transition" in ran
                                          or not (out / "fig10.png").exists()):
        plot_fig10(results["fig10_transition"], results.get("scenario_1"), out, mode)
    rows = [table_row(j, results[j.key], mode) if j.key in results
            else failed_row(j, failed.get(j.key), mode) for j in everything]
    wall = _time.perf_counter() - wall0
    sim_wall = sum(float(ds.attrs.get("wall_time_s", 0.0)) for ds in results.values())
    write_table(rows, out, mode, wall, sim_wall)
    log(f"ran {len(ran)}, skipped {len(skipped)} jobs in {wall:.0f} s; wrote {out / 'table.csv'}"
        f" and {out / 'table.md'}")
    return Summary(out, ran, skipped, rows, wall, interrupted)
