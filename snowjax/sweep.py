"""Parameter sweeps over (eta_a, eta_f, mu_g): the grid, and its members through one rollout.

A sweep is the grid ``eta_a x eta_f x mu_g`` on one packing and one start option (the
:class:`snowjax.spec.RunSpec` fields other than the three swept numbers are shared). Its members
run through :func:`snowjax.rollout.rollout`, ``batch_size`` at a time, each by the procedure of
``snowjax run``: by default the slots are a work queue; ``queue=False`` runs fixed batches, as
every Dask task does (:mod:`snowjax.sweep_dask`). The file (:mod:`snowjax.sweep_file`) is
rewritten as members finish, so an interrupted sweep resumes without redoing them.

Example::

    sw = SweepSpec((0.1, 1, 10), (0.1, 1, 10), (0.5,), base=quick_spec(RunSpec()))
    ds = run_sweep(sw, out="sweep.nc")
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from pathlib import Path

import jax
import numpy as np
import xarray as xr

from .engine import BatchEngine, member_params
from .rollout import Member, Protocol, Record, rollout, terminate_as_interrupt
from .setup import Column, build_column
from .spec import RunSpec
from .sweep_file import empty_dataset, fill_member, read_existing, sweep_to_dataset

__all__ = ["SweepSpec", "run_sweep", "run_members", "sweep_to_dataset", "member_params",
           "BatchEngine"]

DONE = ("complete", "not-steady")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A grid of (eta_a, eta_f, mu_g) on the set-up, rule and times of ``base``."""

    eta_a: tuple
    eta_f: tuple
    mu_g: tuple
    base: RunSpec = RunSpec()
    batch_size: int = 8
    points: tuple | None = None  # index triples (i_a, i_f, i_g) to run; None: the whole grid

    def __post_init__(self):
        for name in ("eta_a", "eta_f", "mu_g"):
            vals = tuple(float(v) for v in getattr(self, name))
            if not vals:
                raise ValueError(f"sweep: {name} needs at least one value")
            if len(set(vals)) != len(vals):
                raise ValueError(f"sweep: {name} values must be distinct, got {vals}")
            object.__setattr__(self, name, vals)
        b = self.base
        if b.steady_window < 2 * b.record_interval:
            raise ValueError(f"sweep: steady_window ({b.steady_window} s) must span at least two "
                             f"record intervals ({b.record_interval} s)")
        if int(self.batch_size) < 1:
            raise ValueError(f"sweep: batch_size must be >= 1, got {self.batch_size}")
        if self.points is not None:
            pts = tuple(tuple(int(i) for i in ix) for ix in self.points)
            shape = self.shape
            for ix in pts:
                if len(ix) != 3 or not all(0 <= i < n for i, n in zip(ix, shape, strict=True)):
                    raise ValueError(f"sweep: point index {ix} outside the grid {shape}")
            if not pts:
                raise ValueError("sweep: points needs at least one member")
            if len(set(pts)) != len(pts):
                raise ValueError("sweep: points must be distinct")
            object.__setattr__(self, "points", tuple(sorted(pts)))
        for a in self.eta_a:  # validate each value through RunSpec's own checks
            dataclasses.replace(self.base, eta_a=a)
        for f in self.eta_f:
            dataclasses.replace(self.base, eta_f=f)
        for g in self.mu_g:
            dataclasses.replace(self.base, ground_friction=g)

    @property
    def shape(self) -> tuple[int, int, int]:
        return len(self.eta_a), len(self.eta_f), len(self.mu_g)

    def members(self) -> list[tuple[int, int, int]]:
        """Index triples of the members to run (row-major grid order)."""
        if self.points is not None:
            return list(self.points)
        return [tuple(int(i) for i in ix) for ix in np.ndindex(*self.shape)]

    @classmethod
    def from_points(cls, points, base: RunSpec = RunSpec(), batch_size: int = 8) -> SweepSpec:
        """A sweep of listed (eta_a, eta_f, mu_g) members: the grid axes are the distinct values,
        and the cells of the grid that are not listed keep ``status = "not-requested"``."""
        pts = [tuple(float(v) for v in p) for p in points]
        if not pts or any(len(p) != 3 for p in pts):
            raise ValueError("sweep: each point needs three numbers (eta_a, eta_f, mu_g), got "
                             f"{points!r}")
        axes = [tuple(sorted({p[k] for p in pts})) for k in range(3)]
        idx = tuple(tuple(axes[k].index(p[k]) for k in range(3)) for p in pts)
        return cls(axes[0], axes[1], axes[2], base=base, batch_size=batch_size, points=idx)

    def key(self) -> str:
        """Identity of the sweep in a file: grids + shared spec (resume checks it)."""
        from .io import spec_to_json

        key = {"eta_a": self.eta_a, "eta_f": self.eta_f, "mu_g": self.mu_g,
               "base": json.loads(spec_to_json(self.base))}
        if self.points is not None:
            key["points"] = [list(ix) for ix in self.points]
        return json.dumps(key, sort_keys=True)

    def same_as(self, stored: str | None) -> bool:
        """Whether ``stored`` (a file's ``snowjax_sweep``) is this sweep: the same grids and
        points, and the same shared spec as RunSpecs (options added since count at their
        defaults)."""
        from .io import same_spec

        if stored is None:
            return False
        if stored == self.key():
            return True
        try:
            old, now = json.loads(stored), json.loads(self.key())
        except ValueError:
            return False
        if not isinstance(old, dict) or "base" not in old:
            return False
        base = old.pop("base")
        now.pop("base")
        return old == now and same_spec(json.dumps(base), self.base)


def _batch_size(sw: SweepSpec, ndev: int, live: int | None = None) -> int:
    """Members per compiled batch: ``sw.batch_size`` (or ``live``) rounded up to a multiple of
    the device count."""
    b = int(sw.batch_size) if live is None else int(live)
    return int(math.ceil(b / ndev) * ndev) if ndev > 1 else b


def _member_values(sw: SweepSpec, ix) -> tuple[float, float, float]:
    a, f, g = ix
    return sw.eta_a[a], sw.eta_f[f], sw.mu_g[g]


def _nearest_done(sw: SweepSpec, ix, done: dict):
    """The finished member nearest to ``ix`` in (log10 eta_a, log10 eta_f, mu_g / 0.2)."""
    if not done:
        return None
    a, f, g = _member_values(sw, ix)

    def dist(jx):
        b, e, h = _member_values(sw, jx)
        return (math.log10(a / b) ** 2 + math.log10(f / e) ** 2 + ((g - h) / 0.2) ** 2, jx)

    return min(dist(jx) for jx in done)[1]


def run_members(engine: BatchEngine, sw: SweepSpec, members: list, refill: bool = True,
                starts=None, progress=None, on_result=None, record: Record = Record(),
                resume: dict | None = None, checkpoint=None):
    """Members ``members`` (index triples) of ``sw`` through :func:`snowjax.rollout.rollout`
    in ``sw.batch_size`` slots; ``starts(k)``: a State for member k, or None (the common
    start); ``resume``: {index triple: Progress} to continue from; ``checkpoint(f)``: called
    with {index triple: Progress} of the live members every 5 minutes and on an interrupt.
    Returns the :class:`snowjax.rollout.RunResult` of each member."""
    values = np.array([_member_values(sw, ix) for ix in members])
    params = engine.params(values[:, 0], values[:, 1], values[:, 2])
    mems = []
    for k, (a, f, g) in enumerate(values):
        spec = dataclasses.replace(sw.base, eta_a=float(a), eta_f=float(f),
                                   ground_friction=float(g))
        start = None if starts is None else (lambda k=k: starts(k))
        mems.append(Member(spec, jax.tree_util.tree_map(lambda v, k=k: v[k], params),
                           start=start, reset_clock=True,
                           progress=(resume or {}).get(tuple(members[k]))))
    slots = _batch_size(sw, len(engine.devices), min(len(members), sw.batch_size))
    save = None
    if checkpoint is not None:
        def save(prog):
            checkpoint({tuple(members[k]): p for k, p in prog.items()})
    return rollout(engine, mems, Protocol.of(sw.base), record, slots=slots, refill=refill,
                   progress=progress, on_result=on_result, checkpoint=save)


def run_sweep(sw: SweepSpec, out=None, column: Column | None = None, devices=None,
              progress: bool = False, max_batches: int | None = None, scheduler=None,
              warm_start: bool = False, queue: bool = True) -> xr.Dataset:
    """Run every pending member of ``sw``; with ``out``, rewrite the file as members finish
    and resume an existing file of the same sweep.

    Args:
      sw: the sweep; out: its netCDF file; column: the packing (default: built from the base).
      devices: JAX devices the batches are split over; progress: a progress bar.
      max_batches: stop after this many batches' worth of members (tests).
      scheduler: a Dask scheduler address or ``distributed.Client``: the batches run as tasks
        on that cluster (:mod:`snowjax.sweep_dask`) and merge into the same Dataset.
      warm_start: start each later member from the final state of the nearest member finished
        in this call (log eta_a, log eta_f, mu_g); this changes the start condition (flows
        with hysteresis can settle elsewhere), so it is off by default; ``warm_from`` records
        each member's source. In-process only.
      queue: the slots are a work queue (default); False: fixed batches, each until its
        slowest member is done.

    Example::

        run_sweep(SweepSpec((0.1, 10), (0.1, 10), (0.5,), base=spec), out="sweep.nc")
    """
    from . import checkpoint as ckpt
    from .io import write_dataset

    if warm_start and scheduler is not None:
        raise ValueError("sweep: warm starts need the in-process engine (the states stay in "
                         "this process); drop --warm-start or --scheduler")
    base = sw.base
    if column is None:
        column = build_column(base.config, base.seed)
    engine = BatchEngine(column, base, devices=devices)
    out = Path(out) if out is not None else None
    ds = read_existing(out, sw) if out is not None and out.exists() else None
    if ds is None:
        ds = empty_dataset(sw, engine.sigma_ref)
    todo = [ix for ix in sw.members() if str(ds["status"].values[ix]) not in DONE
            and not str(ds["status"].values[ix]).startswith("failed")]
    ndev = len(engine.devices) if scheduler is None else 1
    size = _batch_size(sw, ndev)
    batches = [todo[k:k + size] for k in range(0, len(todo), size)]
    if max_batches is not None:
        batches = batches[:max_batches]
    ds.attrs["scheduler"] = "in-process" if scheduler is None else "dask"
    ds.attrs["warm_start"] = int(bool(warm_start))
    ds.attrs["batching"] = "queue" if scheduler is None and queue else "fixed"
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(sw.members()), initial=len(sw.members()) - len(todo),
                   unit="member", desc="sweep")
    wall0 = _time.perf_counter()

    def absorb(members, results, sources=None):
        nonlocal wall0
        for k, (ix, res) in enumerate(zip(members, results, strict=True)):
            src = None if sources is None else sources[k]
            fill_member(ds, ix, res, "" if src is None
                        else "{:g}, {:g}, {:g}".format(*_member_values(sw, src)))
        ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
            _time.perf_counter() - wall0)
        wall0 = _time.perf_counter()
        ds.attrs["neighbor_reallocations"] = int(engine.reallocations)
        if out is not None:
            write_dataset(sweep_to_dataset(ds), out)
        if bar is not None:
            bar.update(sum(r.status != "interrupted" for r in results))

    try:
        if scheduler is None:
            members = [ix for b in batches for ix in b]
            done_states: dict = {}
            sources: dict = {}

            def start_for(k):
                if not (warm_start and done_states):
                    return None
                jx = sources[k] = _nearest_done(sw, members[k], done_states)
                return done_states[jx]

            def on_result(k, res):
                if warm_start and not res.error_code and res.status != "interrupted":
                    done_states[members[k]] = res.state
                absorb([members[k]], [res], [sources.get(k)])

            def tick(done, total, t):
                if bar is not None:
                    bar.set_postfix_str(f"latest member at t={t:.2f} s")

            cpath = ckpt.checkpoint_path(out) if out is not None else None
            saved: dict = {}
            if cpath is not None and cpath.exists():
                try:
                    saved = ckpt.load(cpath, sw.key())[0]
                except ckpt.CheckpointError:
                    saved = {}  # another sweep's or a corrupt checkpoint: start those again

            def save(prog):
                ckpt.save(cpath, sw.key(), prog)

            if members:
                with terminate_as_interrupt():
                    results = run_members(engine, sw, members, refill=queue, starts=start_for,
                                          progress=tick, on_result=on_result,
                                          record=Record(state=warm_start), resume=saved,
                                          checkpoint=save if cpath is not None else None)
                if cpath is not None and all(r is not None and r.status != "interrupted"
                                             for r in results):
                    cpath.unlink(missing_ok=True)
        else:
            from .sweep_dask import remote_batches

            for members, results in remote_batches(sw, column, batches, scheduler):
                absorb(members, results)
    finally:
        if bar is not None:
            bar.close()
    return sweep_to_dataset(ds)
