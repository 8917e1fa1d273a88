"""One simulation end to end: the paper's procedure as a batch of one.

``run(spec)`` packs the column, starts the flow, waits until the kinetic energy is steady,
records ``record_duration`` of snapshots and coarse-grains them (:func:`snowjax.rollout.rollout`
with one member). ``run_to_file(spec, out)`` adds what a long job needs: progress, SIGTERM and
Ctrl-C handled alike (the file is written with ``status = "interrupted"``), a checkpoint every
few minutes, and a resume of an interrupted or killed run by the same command.

Example::

    res = run(RunSpec(eta_a=0.1, eta_f=10, ground_friction=0.5))
    run_to_file(RunSpec(), "s1.nc")  # rerun the same line after a kill: it resumes
"""

from __future__ import annotations

import datetime as _dt
import time as _time
from collections.abc import Callable
from pathlib import Path

import jax.numpy as jnp

from . import checkpoint as ckpt
from .engine import WarmStart, engine_for, make_params, snapshot
from .recording import ProfileSet, coarse_grain_frames
from .rollout import (
    ChunkEvent,
    Member,
    Protocol,
    Record,
    RunResult,
    SimulationError,
    rollout,
    terminate_as_interrupt,
)
from .spec import RunSpec
from .stability import check_time_step

__all__ = ["RunSpec", "RunResult", "run", "run_to_file", "make_params", "snapshot", "WarmStart",
           "ChunkEvent", "ProfileSet", "coarse_grain_frames", "Done"]


class Done(RuntimeError):
    """``run_to_file``: the file holds a finished run of the same spec (left as it is)."""


def run(spec: RunSpec, progress: bool = True, *, schedule=None,
        warm_start: WarmStart | None = None,
        on_chunk: Callable[[ChunkEvent], None] | None = None, record: Record = Record(),
        checkpoint=None, checkpoint_every: float = 300.0, settings: str | None = None,
        resume: dict | None = None) -> RunResult:
    """Run ``spec`` to steady state, record and coarse-grain.

    Args:
      spec: the run. progress: a tqdm line (simulated time, steps/s, kinetic energy).
      schedule: parameters that change in time (``.at(t)``, e.g.
        :class:`snowjax.params.LinearRamp`) instead of the spec's; ``RunResult.params`` still
        holds the spec's.
      warm_start: continue from a :class:`WarmStart` of the same column; simulated time goes on
        from its time, and t_min / t_max count from there.
      on_chunk: ``f(ChunkEvent)`` after every chunk.
      record: what to keep (:class:`snowjax.rollout.Record`).
      checkpoint: a path to write a checkpoint to every ``checkpoint_every`` s [wall] and on an
        interrupt; settings: the JSON it is keyed by (default: the spec's).
      resume: a checkpoint's ``load`` result to continue from.

    Raises SimulationError when the flow fails (NaN, runaway overlap, lost bond).

    Example::

        res = run(RunSpec(eta_a=2, eta_f=1, ground_friction=0.4), progress=False)
        res.profiles.velocity  # m/s on res.profiles.height
    """
    from .io import spec_to_json

    wall0 = _time.perf_counter()
    cfg = spec.config
    engine = engine_for(spec)
    params, _ = make_params(spec, engine.total_mass)
    check_time_step(cfg, params)
    dtype = jnp.dtype(cfg.dtype)
    p = params.astype(dtype) if schedule is None else schedule.astype(dtype)
    start = None if warm_start is None else engine.warm_state(warm_start)
    if schedule is not None:
        check_time_step(cfg, schedule.at(0.0 if start is None else float(start.time)))
    prior_wall = 0.0
    progress_in = None
    if resume is not None:
        prog, extra = resume
        progress_in = prog[0]
        prior_wall = float(extra.get("wall_time", 0.0))
    member = Member(spec, p, start, progress=progress_in)
    settings = spec_to_json(spec) if settings is None else settings

    def save(prog):
        if 0 in prog:
            ckpt.save(checkpoint, settings, prog,
                      {"wall_time": prior_wall + _time.perf_counter() - wall0})

    bar = _bar(spec, engine.config.dt) if progress else None
    hooks = [h for h in (bar, on_chunk) if h is not None]

    def each(ev):
        for h in hooks:
            h(ev)

    try:
        with terminate_as_interrupt():
            (res,) = rollout(engine, [member], Protocol.of(spec), record,
                             on_chunk=each if hooks else None,
                             checkpoint=save if checkpoint is not None else None,
                             checkpoint_every=checkpoint_every)
    finally:
        if bar is not None:
            bar.close()
    if res.error_code:
        step = res.steps + 1
        raise SimulationError("simulation failed", step, step * cfg.dt, res.error_code)
    res.wall_time = prior_wall + _time.perf_counter() - wall0
    return res


class _bar:
    """The progress line of one run."""

    def __init__(self, spec: RunSpec, dt: float):
        from tqdm.auto import tqdm

        self.tqdm = tqdm(total=None, unit="s", desc=f"{spec.name}: transient",
                         bar_format="{desc} t={n:.1f} s [{elapsed}] {postfix}")
        self.n_frames = Protocol.of(spec).n_frames
        self.frames, self.wall0, self.steps0, self.dt = 0, _time.perf_counter(), None, dt

    def __call__(self, ev: ChunkEvent):
        o = ev.observation
        self.tqdm.n = o.time
        if ev.phase == "recording":
            self.frames += 1
            self.tqdm.set_description(self.tqdm.desc.replace("transient", "recording"))
            self.tqdm.set_postfix_str(f"frame {self.frames}/{self.n_frames}, "
                                      f"KE={o.kinetic_energy:.4g}")
            return
        steps = o.time / self.dt
        if self.steps0 is None:
            self.steps0, self.wall0 = steps, _time.perf_counter()
        rate = (steps - self.steps0) / max(_time.perf_counter() - self.wall0, 1e-9)
        self.tqdm.set_postfix_str(f"{rate:,.0f} steps/s, KE={o.kinetic_energy:.4g} J/m, "
                                  f"<v>={o.mean_velocity:.3g} m/s, bonds={o.bonds:.0f}")

    def close(self):
        self.tqdm.close()


def run_to_file(spec: RunSpec, out, progress: bool = True, overwrite: bool = False,
                checkpoint_every: float = 300.0, finish: Callable | None = None,
                settings: str | None = None, **kwargs) -> tuple[RunResult, object]:
    """Run ``spec`` into the netCDF file ``out``, resuming an interrupted or killed run.

    Args:
      spec: the run; out: the result file; progress: a progress line.
      overwrite: run again even if ``out`` holds a finished run (its checkpoint is dropped).
      checkpoint_every: wall seconds between checkpoints (``OUT.checkpoint``).
      finish: ``f(result, dataset) -> dataset`` before writing (extra variables).
      settings: the JSON the checkpoint is keyed by (default: the spec's).
      kwargs: passed to :func:`run`.

    Returns (result, dataset as written). Raises :class:`Done` when ``out`` already holds a
    finished run of this spec, ValueError (naming the difference) when it or its checkpoint
    holds another spec, and :class:`snowjax.checkpoint.CheckpointError` for a corrupt one.

    Example::

        run_to_file(RunSpec(), "s1.nc")  # killed? the same call resumes from the checkpoint
    """
    import json

    from .io import read_result, result_to_dataset, same_spec, spec_to_json, write_dataset

    out = Path(out)
    cpath = ckpt.checkpoint_path(out)
    settings = spec_to_json(spec) if settings is None else settings
    history = None
    if overwrite:
        cpath.unlink(missing_ok=True)
    elif out.exists():
        ds = read_result(out)
        old = ds.attrs.get("snowjax_spec")
        if not same_spec(old, spec):
            diff = ckpt.differences(json.loads(old or "{}"), json.loads(spec_to_json(spec)))
            raise ValueError(f"{out} holds another run ({'; '.join(diff)}); use another --out, "
                             "or --overwrite to replace it")
        if ds.attrs.get("status") != "interrupted":
            raise Done(f"{out} already holds a finished run (status {ds.attrs.get('status')}); "
                       "left as it is (--overwrite runs it again)")
        history = ds.attrs.get("history")
    resume = ckpt.load(cpath, settings) if cpath.exists() else None
    t_resume = float(resume[0][0].times[-1]) if resume and resume[0][0].times else 0.0
    res = run(spec, progress, checkpoint=cpath, checkpoint_every=checkpoint_every,
              settings=settings, resume=resume, **kwargs)
    ds = result_to_dataset(res)
    lines = [history] if history else []
    if resume is not None:
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        lines.append(ds.attrs["history"])
        lines.append(f"{now}: resumed at t = {t_resume:.6g} s from {cpath.name}")
        ds.attrs["history"] = "\n".join(lines)
    elif history:
        ds.attrs["history"] = "\n".join([history, ds.attrs["history"]])
    if finish is not None:
        ds = finish(res, ds)
    write_dataset(ds, out)
    if res.status != "interrupted":
        cpath.unlink(missing_ok=True)
    return res, ds
