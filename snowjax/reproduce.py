"""``snowjax reproduce``: run the paper's studies into one directory, resumably.

:func:`reproduce` runs every job of :func:`snowjax.catalogue.jobs` (scenarios 1-7, Fig 7,
Fig 10) into ``DIR/<job>.nc``, for one or several packing seeds, draws the figures
(:mod:`snowjax.plot`, seed 0) and writes the table (:mod:`snowjax.repro_table`: means and
spreads over the seeds). A finished job is skipped on a rerun; an interrupted one resumes
from its checkpoint; a failed one is recorded in ``<job>.failed.json``. The Fig 7 jobs run as
members of one batched rollout. What each study is and what was found: ``docs/REPRODUCE.md``.

Example::

    summary = reproduce("repro/", quick=True)
    summary.rows[0]["slip_velocity_snowjax"]
"""

from __future__ import annotations

import dataclasses
import json
import time as _time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .analysis import SHAPE_EQUIVALENT, classify_shape, profile_metrics
from .catalogue import FULL, QUICK, Job, Mode, jobs, with_reading
from .params import LinearRamp, cohesion_from_eta
from .plot import plot_fig7, plot_fig10, plot_scenario_job
from .repro_table import TABLE_COLUMNS, failed_row, seed_rows, table_row, write_table
from .setup import Start

__all__ = [
    "Mode", "QUICK", "FULL", "Job", "jobs", "with_reading", "reproduce", "profile_metrics",
    "classify_shape", "TABLE_COLUMNS", "SHAPE_EQUIVALENT", "job_done", "failed_row",
    "seed_rows",
]


def _job_json(job: Job) -> str:
    from .io import spec_to_json

    return json.dumps({"key": job.key, "study": job.study, "spec": json.loads(spec_to_json(
        job.spec)), "depends": job.depends, "extra": job.extra}, sort_keys=True)


def _same_job(stored: str | None, job: Job) -> bool:
    """Whether ``stored`` (a file's ``reproduce_job``) describes ``job``. The specs are compared
    as RunSpecs, so a file written before a Config option existed (its JSON lacks the field,
    which takes its default) still counts as the same job."""
    from .io import same_spec

    if stored is None:
        return False
    if stored == _job_json(job):
        return True
    try:
        rec = json.loads(stored)
    except ValueError:
        return False
    return (isinstance(rec, dict) and rec.get("key") == job.key and rec.get("study") == job.study
            and rec.get("depends") == job.depends and rec.get("extra") == job.extra
            and same_spec(json.dumps(rec.get("spec")), job.spec))


def _failure(out: Path, job: Job) -> str | None:
    """The recorded error of a failed run of exactly ``job``, if any."""
    path = out / f"{job.key}.failed.json"
    if not path.exists():
        return None
    try:
        rec = json.loads(path.read_text())
    except ValueError:
        return None
    return rec["error"] if _same_job(rec.get("job"), job) else None


def job_done(path: Path, job: Job) -> bool:
    """Whether ``path`` holds a finished result of exactly ``job`` (see module docs)."""
    from .io import read_dataset

    if not path.exists():
        return False
    try:
        ds = read_dataset(path)
    except Exception:  # noqa: BLE001 - an unreadable file is simply redone
        return False
    return (_same_job(ds.attrs.get("reproduce_job"), job)
            and ds.attrs.get("status") in ("complete", "not-steady"))


def _run_job(job: Job, out: Path, progress: bool, mode: Mode):
    """Run one job alone (:func:`snowjax.run.run`) and write its file, resuming from its
    checkpoint when an earlier run was interrupted or killed; returns (dataset, interrupted)."""
    import datetime as _dt

    from . import checkpoint as ckpt
    from .io import (
        add_final_state,
        read_dataset,
        result_to_dataset,
        warm_start_from_dataset,
        write_dataset,
    )
    from .rollout import Record
    from .run import run

    kwargs: dict[str, Any] = {}
    record = Record()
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
        record = Record(time_profiles=int(round(job.extra["profile_window"]
                                                / job.spec.record_interval)))
    path = out / f"{job.key}.nc"
    cpath = ckpt.checkpoint_path(path)
    settings = _job_json(job)
    resume = None
    if cpath.exists():
        try:
            resume = ckpt.load(cpath, settings)
        except ckpt.CheckpointError:
            cpath.unlink()  # another job's or a corrupt checkpoint: start again
    result = run(job.spec, progress=progress, record=record, checkpoint=cpath,
                 settings=settings, resume=resume, **kwargs)
    ds = result_to_dataset(result)
    if resume is not None and resume[0][0].times:
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        ds.attrs["history"] += (f"\n{now}: resumed at t = {resume[0][0].times[-1]:.6g} s "
                                f"from {cpath.name}")
    ds = add_final_state(ds, result.final_state, result.final_mobile)
    ds.attrs["reproduce_job"] = settings
    ds.attrs["reproduce_mode"] = mode.name
    ds.attrs["reproduce_study"] = job.study
    ds.attrs["reproduce_engine"] = "snowjax.run.run (one job at a time)"
    if result.time_profiles is not None:
        ds = result.time_profiles.add_to(ds)
        sch = kwargs["schedule"]
        ds.attrs["warm_start_from"] = job.depends
        ds.attrs["ramp_t0_s"], ds.attrs["ramp_t1_s"] = float(sch.t0), float(sch.t1)
        for name in job.extra["ramped"]:
            ds.attrs[f"ramp_{name}_start"] = float(getattr(sch.start, name))
            ds.attrs[f"ramp_{name}_end"] = float(getattr(sch.end, name))
    write_dataset(ds, path)
    if result.status != "interrupted":
        cpath.unlink(missing_ok=True)
    return read_dataset(path), result.status == "interrupted"


# -- batched jobs: members that share a shape run as one rollout

BATCHED_STUDIES = ("fig7a", "fig7b")


def _group_key(job: Job) -> str:
    """Jobs with the same key share everything but (eta_a, eta_f, mu_g) and the start, so they
    can run as members of one batch."""
    from .io import spec_to_json

    shared = dataclasses.replace(job.spec, eta_a=1.0, eta_f=1.0, ground_friction=0.5,
                                 start=Start(), name="")
    return spec_to_json(shared)


def _run_batched(group: list[Job], out: Path, mode: Mode, progress: bool, slots: int,
                 devices=None, emit=None):
    """Run ``group`` (jobs of one :func:`_group_key`) through ``slots`` batch slots of one
    rollout, as a work queue; ``emit(job, dataset or None, error or None)`` is called as each
    member finishes, after its file is written. A member that fails (its error bits set) does
    not stop the others. Raises KeyboardInterrupt after an interrupt (finished jobs written)."""
    import jax

    from .engine import engine_for
    from .io import add_final_state, read_dataset, result_to_dataset, write_dataset
    from .rollout import Member, Protocol, rollout

    spec = group[0].spec
    engine = engine_for(spec, devices=devices)
    values = np.array([[j.spec.eta_a, j.spec.eta_f, j.spec.ground_friction] for j in group])
    params = engine.params(values[:, 0], values[:, 1], values[:, 2])
    # live members are checkpointed, keyed by job, and continue from there after a kill
    from . import checkpoint as ckpt

    cpath = out / "batched_jobs.checkpoint"
    settings = json.dumps({"mode": mode.name, "group": _group_key(group[0])})
    saved: dict = {}
    if cpath.exists():
        try:
            saved = ckpt.load(cpath, settings)[0]
        except ckpt.CheckpointError:
            saved = {}  # another group's or a corrupt checkpoint: those jobs start again
    members = [Member(j.spec, jax.tree_util.tree_map(lambda v, k=k: v[k], params),
                      progress=saved.get(j.key)) for k, j in enumerate(group)]

    def save(prog):
        ckpt.save(cpath, settings, {group[k].key: p for k, p in prog.items()})
    bar = tick = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(group), unit="job", desc="batched jobs")

        def tick(done, total, t):
            bar.n = done
            bar.set_postfix_str(f"latest member at t={t:.1f} s")

    interrupted = []

    def on_result(k, res):
        job = group[k]
        if res.status == "interrupted":
            interrupted.append(job.key)
            return
        if res.error_code:
            emit(job, None, res.status)
            return
        ds = result_to_dataset(res)
        ds = add_final_state(ds, res.final_state, res.final_mobile)
        ds.attrs["reproduce_job"] = _job_json(job)
        ds.attrs["reproduce_mode"] = mode.name
        ds.attrs["reproduce_study"] = job.study
        ds.attrs["reproduce_engine"] = (
            f"snowjax.rollout.rollout (work queue), {min(slots, len(group))} slots for "
            f"{len(group)} jobs on {len(engine.devices)} device(s); wall_time_s is the job's "
            "share of the batch while it held a slot")
        write_dataset(ds, out / f"{job.key}.nc")
        emit(job, read_dataset(out / f"{job.key}.nc"), None)

    try:
        rollout(engine, members, Protocol.of(spec), slots=slots, progress=tick,
                on_result=on_result, checkpoint=save)
    finally:
        if bar is not None:
            bar.close()
    if interrupted:
        raise KeyboardInterrupt(f"interrupted: {', '.join(interrupted)}")
    cpath.unlink(missing_ok=True)


def _params_from_attrs(ds):
    from .params import Params

    return Params(**{k: float(ds.attrs[f"param_{k}"]) for k in Params._fields})


class Summary(NamedTuple):
    out: Path
    ran: list[str]
    skipped: list[str]
    rows: list[dict]
    wall_time: float
    interrupted: bool


def reproduce(out, quick: bool = False, only: list[str] | None = None, progress: bool = True,
              mode: Mode | None = None, log: Callable[[str], None] = print,
              batch_size: int = 8, devices=None, seeds: int = 1) -> Summary:
    """Run (or resume) the reproduction into directory ``out``; see the module docstring.

    ``seeds``: every job runs with packing seeds 0 .. seeds - 1 (:func:`jobs`); the table's
    rows are means over them with ``<column>_spread`` columns.

    SIGTERM is handled like Ctrl-C: the running job is written as "interrupted" (with a
    checkpoint it resumes from) and the call returns.
    """
    from .rollout import terminate_as_interrupt

    with terminate_as_interrupt():
        return _reproduce(out, quick, only, progress, mode, log, batch_size, devices, seeds)


def _reproduce(out, quick, only, progress, mode, log, batch_size, devices, seeds) -> Summary:
    """The body of :func:`reproduce`.

    ``only``: job keys or study names ("scenario", "fig7a", "fig7b", "fig10") to restrict to
    (a seed-0 key selects its other seeds too); a dependency (scenario_1 for the transition)
    is added. ``mode`` overrides quick/full.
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
    todo = jobs(mode, seeds)
    everything = list(todo)
    if only:
        known = {j.key for j in todo} | {j.study for j in todo}
        unknown = sorted(set(only) - known)
        if unknown:
            raise ValueError(f"unknown job or study {unknown}; allowed: {sorted(known)}")
        keep = {j.key for j in todo if j.key in only or j.row in only or j.study in only}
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
    for job in everything:
        path = out / f"{job.key}.nc"
        if job.key not in results and job.key not in failed:
            if job_done(path, job):
                results[job.key] = read_dataset(path)
            elif _failure(out, job) is not None:
                failed[job.key] = _failure(out, job)
    # figures: the scenarios' of seed 0, Fig 7's of every seed; for jobs run now, or whose
    # picture is missing
    for job in todo:
        ds = results.get(job.key)
        if ds is None or job.study != "scenario" or job.base is not None:
            continue
        if job.key in ran or not (out / f"{job.key}_particles.png").exists():
            plot_scenario_job(job, ds, out)
    if any(k.startswith("fig7") for k in results) and (
            any(k.startswith("fig7") for k in ran) or not (out / "fig7.png").exists()):
        plot_fig7({k: ds for k, ds in results.items() if k.startswith("fig7")}, out, mode,
                  failed=tuple(j for j in todo if j.key in failed and j.study.startswith("fig7")),
                  reasons=failed)
    if "fig10_transition" in results and ("fig10_transition" in ran
                                          or not (out / "fig10.png").exists()):
        plot_fig10(results["fig10_transition"], results.get("scenario_1"), out, mode)
    runs = [table_row(j, results[j.key], mode) if j.key in results
            else failed_row(j, failed.get(j.key), mode) for j in everything]
    rows = seed_rows(runs, everything)
    wall = _time.perf_counter() - wall0
    sim_wall = sum(float(ds.attrs.get("wall_time_s", 0.0)) for ds in results.values())
    write_table(rows, out, mode, wall, sim_wall, runs=runs if seeds > 1 else None)
    log(f"ran {len(ran)}, skipped {len(skipped)} jobs in {wall:.0f} s; wrote {out / 'table.csv'}"
        f" and {out / 'table.md'}")
    return Summary(out, ran, skipped, rows, wall, interrupted)
