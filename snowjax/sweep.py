"""Batched parameter sweeps over (eta_a, eta_f, mu_g): one compiled program per batch.

A sweep is the grid ``eta_a x eta_f x mu_g`` on one packing and one start option
(``RunSpec`` fields other than the three swept numbers are shared). Members are run in batches of
``batch_size``: the batch is a leading axis on every leaf of :class:`snowjax.state.State` and of
:class:`snowjax.params.Params`, stepped with ``jit(vmap(step_fn))`` inside one ``lax.scan``.

Neighbour rebuilds. Under ``vmap`` a per-member ``lax.cond`` becomes a select that evaluates the
rebuild for every member at every step. The batch step therefore uses
``simulator(..., auto_rebuild=False)`` and decides *outside* ``vmap``, once per step: if any
member's criterion (:func:`snowjax.step.needs_rebuild`) asks for it, the batch takes the rebuild
branch, and only the members that asked take the rebuilt list (a per-member select); otherwise
no rebuild is computed. Each member is rebuilt exactly when it would be when run alone.

Devices. With more than one local JAX device (on CPU:
``XLA_FLAGS=--xla_force_host_platform_device_count=2``) the batch axis is split over a 1-D mesh
with ``jax.shard_map``: each device steps its own sub-batch and takes its own rebuild decision.

Failures are per member. A step that sets an error bit (NaN, runaway overlap, stale list, lost
bond) is not applied: the member stays frozen at its last good state with the bit set, and its
``status`` says what happened; the other members go on. A neighbour-list overflow in any member
reallocates one larger list for the whole batch (all members must share its PyTree structure: it
is allocated once, from the member with the most pairs, and the others are rebuilt from it) and
the chunk is redone from its start, as :class:`snowjax.rollout.Runner` does for one run.

Procedure per member (as :func:`snowjax.run.run`): chunks of ``record_interval`` until its
kinetic energy is steady (:func:`snowjax.rollout.steady_state`) or ``t_max``, then
``record_duration`` of snapshots coarse-grained with :func:`snowjax.run.coarse_grain_frames` on
the common height grid ``k 2 r_bar``. In-process sweeps feed the ``batch_size`` slots as a work
queue (:func:`run_queue`): a member that is done leaves its slot to the next one, so members that
stop early do not wait for the slowest. Fixed batches (:func:`run_batch`, ``queue=False``,
``--fixed-batches``, and every Dask task) run until all their members are steady and record them
together.

Output (:func:`sweep_to_dataset`): dimensions ``eta_a, eta_f, mu_g, height``; the profile variables
of :mod:`snowjax.io` on all four; per member ``status`` ("pending", "complete", "not-steady",
"failed: ..."), ``error_code``, ``steady_time``, ``flow_height``, ``final_kinetic_energy``,
``final_mean_velocity``, ``final_bond_count``, ``steps``. The file is rewritten atomically as
members (queue) or batches (fixed) finish, so an interrupted sweep resumes (:func:`run_sweep`
with the same ``out``) without redoing finished members.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import time as _time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from . import __version__
from .params import Params, cohesion_from_eta, reference_stress, validate_params
from .rollout import observe as rollout_observe
from .rollout import steady_state
from .rules import make_rule
from .run import RunSpec, coarse_grain_frames, snapshot
from .setup import Column, bond_all_contacts, build_column, initial_velocity
from .stability import check_time_step
from .state import ErrorCode, describe_error
from .step import needs_rebuild, simulator
from .table import remap_table_history

__all__ = ["SweepSpec", "BatchEngine", "run_sweep", "run_queue", "sweep_to_dataset",
           "member_params"]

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


def member_params(base: Params, eta_a, eta_f, mu_g, sigma_ref: float, r_mean: float) -> Params:
    """Params of members: F_a, sigma_b from (eta_a, eta_f) (paper Eqs 3-4) and mu_g.

    Works on scalars or on arrays [B] (a batch); differentiable."""
    f_a, sigma_b = cohesion_from_eta(eta_a, eta_f, sigma_ref, r_mean)
    shape = jnp.shape(f_a)
    p = base._replace(bond_force=f_a, bond_strength=sigma_b, ground_friction=mu_g)
    return Params(*(jnp.broadcast_to(jnp.asarray(v), shape) for v in p))


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _select(flag, a, b):
    """Per-member select between two batched PyTrees (flag [B])."""

    def sel(x, y):
        f = flag.reshape(flag.shape + (1,) * (x.ndim - 1))
        return jnp.where(f, x, y)

    return jax.tree_util.tree_map(sel, a, b)


class BatchEngine:
    """Compiled batched chunks on one packing.

    ``engine.init(batch)`` -> batched State [B] from the common start; ``engine.run_chunk(states,
    params, n)`` -> (states, observables [B, 5]), reallocating on overflow. ``B`` must be a
    multiple of the device count when several devices are used.
    """

    def __init__(self, column: Column, spec: RunSpec, devices=None):
        cfg = spec.config
        self.spec, self.column, self.config = spec, column, cfg
        self.system = column.system
        self.rule = make_rule(spec.rule, spec.width)
        self.sim = simulator(self.system, cfg, self.rule, auto_rebuild=False)
        self.devices = list(devices) if devices is not None else jax.devices()
        self.dtype = jnp.dtype(cfg.dtype)
        self.extra_capacity = 0
        self.reallocations = 0
        self._chunks: dict = {}
        self._snap = jax.jit(jax.vmap(lambda s, p: snapshot(s, self.system, p, cfg, self.rule)))
        mass = float(jnp.sum(jnp.where(self.system.mobile, self.system.mass, 0.0)))
        self.sigma_ref = reference_stress(mass, cfg, spec.params)
        vel = initial_velocity(column.position, np.asarray(self.system.mobile), spec.start, cfg)
        st = self.sim.init_fn(column.position, vel)
        if spec.start.bonded:
            st = bond_all_contacts(st, self.system, cfg.length)
        self.start = st

    # -- parameters ---------------------------------------------------------------------------
    def params(self, eta_a, eta_f, mu_g) -> Params:
        p = member_params(self.spec.params, jnp.asarray(eta_a, self.dtype),
                          jnp.asarray(eta_f, self.dtype), jnp.asarray(mu_g, self.dtype),
                          self.sigma_ref, self.config.r_mean)
        for k in range(int(jnp.size(p.bond_force))):
            one = Params(*(float(np.ravel(v)[k]) for v in p))
            validate_params(one)
            check_time_step(self.config, one)
        return p.astype(self.dtype)

    # -- states -------------------------------------------------------------------------------
    def init(self, batch: int):
        return _stack([self.start] * batch)

    def _mesh(self, batch: int):
        n = len(self.devices)
        if n > 1 and batch % n == 0:
            return jax.sharding.Mesh(np.array(self.devices), ("batch",))
        return None

    def _chunk_fn(self, n_steps: int, batch: int):
        key = (n_steps, batch)
        if key in self._chunks:
            return self._chunks[key]
        sim, system = self.sim, self.system
        step = jax.vmap(sim.step_fn, in_axes=(0, 0, None))  # an unbatched barrier token
        need_fn = jax.vmap(lambda s: needs_rebuild(s, sim))

        def rebuild(states, need):
            """Rebuild the members with ``need`` one at a time (a vmapped rebuild would rebuild
            every member whenever one needs it: B times the work)."""
            def body(c):
                s, left = c
                m = jnp.argmax(left)
                one = sim.rebuild_fn(jax.tree_util.tree_map(lambda x: x[m], s))
                s = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x), s, one)
                return s, left.at[m].set(False)

            return jax.lax.while_loop(lambda c: jnp.any(c[1]), body, (states, need))[0]

        def observe(s):
            return jnp.stack([jnp.asarray(x, s.position.dtype) for x in rollout_observe(s, system)])

        def chunk(states, params):
            def body(s, k):
                need = need_fn(s) & (s.error == 0)
                s = rebuild(s, need)
                new = step(s, params, k)
                ok = new.error == 0
                s = _select(ok, new, s)._replace(error=new.error)
                return s, None

            states, _ = jax.lax.scan(body, states, jnp.arange(n_steps, dtype=jnp.int32))
            return states, jax.vmap(observe)(states)

        mesh = self._mesh(batch)
        if mesh is not None:
            spec = jax.sharding.PartitionSpec("batch")
            chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(spec, spec),
                                  out_specs=(spec, spec), check_vma=False)
        fn = jax.jit(chunk)
        self._chunks[key] = fn
        return fn

    def reallocate(self, states):
        """One larger list for the batch, from the member with the most pairs (host)."""
        self.extra_capacity += 1
        self.reallocations += 1
        builder = self.sim.builder
        pos = np.asarray(states.position)
        tables = [builder.allocate(jnp.asarray(pos[m]), extra_capacity=self.extra_capacity)
                  for m in range(pos.shape[0])]
        best = builder.rebuild(jnp.asarray(pos[0]), _with_capacity(tables[0], *_largest(tables)))

        def one(s):
            s = _rebuild_onto(builder, s, best)
            return s._replace(error=(s.error & ~ErrorCode.NEIGHBOR_OVERFLOW).astype(jnp.int32))

        return jax.jit(jax.vmap(one))(states)

    def adopt(self, states: list):
        """Stack member States taken from earlier batches (host or device arrays); members whose
        neighbour list is smaller than the largest are rebuilt into a list of that size."""
        caps = _largest([s.neighbors for s in states])
        template = _with_capacity(jax.tree_util.tree_map(jnp.asarray, states[0].neighbors), *caps)
        out = []
        for s in states:
            s = jax.tree_util.tree_map(jnp.asarray, s)
            same = _largest([s.neighbors]) == caps
            out.append(s if same else _rebuild_onto(self.sim.builder, s, template))
        return _stack(out)

    def run_chunk(self, states, params, n_steps: int, max_reallocations: int = 8):
        batch = int(states.position.shape[0])
        good = states
        while True:
            new, obs = self._chunk_fn(n_steps, batch)(good, params)
            err = np.asarray(new.error)
            fresh = (err & ErrorCode.NEIGHBOR_OVERFLOW) & ~(np.asarray(good.error)
                                                             & ErrorCode.NEIGHBOR_OVERFLOW)
            if np.any(fresh) and self.reallocations < max_reallocations:
                good = self.reallocate(good)
                continue
            return new, np.asarray(obs, dtype=float)

    def snapshots(self, states, params):
        return self._snap(states, params)


def _member_status(code: int, steady: bool, time: float | None = None) -> str:
    """``complete``, ``not-steady`` or ``failed[ at t = T s]: <what>``; ``time``: the time of
    the step that failed, from the member's own start (a failed member is frozen at its last
    good state, one step earlier)."""
    if code:
        at = "" if time is None else f" at t = {time:.4g} s"
        return f"failed{at}: {describe_error(code)}"
    return "complete" if steady else "not-steady"


def run_batch(engine: BatchEngine, params: Params, n_live: int, progress=None,
              start=None) -> list[dict]:
    """Run one batch (members [B], of which the first ``n_live`` are real) to steady state and
    record it. Returns one dict of results per real member (``"state"``: its final State on the
    host, for warm starts; ``"times"`` [chunks] and ``"series"`` [chunks, 5]: the observables
    kinetic energy, mean and max downslope velocity, bond and contact counts after every chunk,
    recording included; ``"frames"``: snapshots recorded). The batch runs until *every* live
    member is steady (or t_max), so a member that settled early keeps running, and its steady
    flag is the one evaluated at the end of the transient. ``start``: batched States to start
    from instead of the common start (warm starts, or members with their own start conditions;
    their clocks are reset to 0 so that t_min and t_max count from the start)."""
    spec, cfg = engine.spec, engine.config
    batch = int(params.bond_force.shape[0])
    if start is None:
        states = engine.init(batch)
    else:
        states = start._replace(time=jnp.zeros_like(start.time), step=jnp.zeros_like(start.step))
    chunk = max(1, int(round(spec.record_interval / cfg.dt)))
    t, times, series = 0.0, [], []
    steady = [None] * batch
    while t < spec.t_max - 1e-9:
        states, obs = engine.run_chunk(states, params, chunk)
        t = float(np.asarray(states.time).max())
        times.append(t)
        series.append(np.asarray(obs))  # to the host once, not again at every steadiness test
        if progress is not None:
            progress(t)
        if t + 1e-9 >= spec.t_min:
            err = np.asarray(states.error)
            ke = np.stack(series)[:, :, 0]
            steady = [steady_state(times, ke[:, m], window=spec.steady_window,
                                   tolerance=spec.steady_tolerance) for m in range(batch)]
            if all(steady[m].steady or err[m] for m in range(n_live)):
                break
    n_frames = max(1, int(round(spec.record_duration / spec.record_interval)))
    frames = []
    for _ in range(n_frames):
        states, obs = engine.run_chunk(states, params, chunk)
        times.append(float(np.asarray(states.time).max()))
        series.append(np.asarray(obs))
        frames.append(engine.snapshots(states, params))
        if progress is not None:
            progress(float(np.asarray(states.time).max()))
    err = np.asarray(states.error)
    obs_all = np.array(series)  # [chunks, B, 5]
    out = []
    for m in range(n_live):
        res = {"error_code": int(err[m]), "steps": int(np.asarray(states.step)[m]),
               "final": series[-1][m], "frames": n_frames,
               "times": np.array(times), "series": obs_all[:, m, :],
               "state": jax.tree_util.tree_map(lambda x, m=m: np.asarray(x[m]), states)}
        st = steady[m]
        res["steady_time"] = float(st.time) if st is not None else float("nan")
        res["steady_drift"] = float(st.relative_drift) if st is not None else float("nan")
        res["status"] = _member_status(int(err[m]), st is not None and st.steady,
                                       float(np.asarray(states.time)[m]) + cfg.dt)
        if not err[m]:
            member_frames = [jax.tree_util.tree_map(lambda x, m=m: x[m], f) for f in frames]
            res["profiles"] = coarse_grain_frames(member_frames, cfg)
        out.append(res)
    return out


def run_queue(engine: BatchEngine, values, starts=None, slots: int = 8, progress=None,
              on_result=None, shrink_after: float | None = None) -> list[dict]:
    """Run members through ``slots`` batch slots as a work queue: each member leaves its slot
    when it is done and the next pending member takes the slot, so the batch never waits for
    its slowest member.

    ``values``: [M, 3] (eta_a, eta_f, mu_g) per member; ``starts``: M States to start from, or
    a function k -> State or None called when member k takes a slot (warm starts from members
    finished by then); None: the common start of ``engine``. Every member follows
    :func:`snowjax.run.run`'s procedure on its own clock (reset to 0 when it joins): chunks of
    ``record_interval`` until its kinetic energy is steady (tested from ``t_min`` on) or
    ``t_max``, then ``record_duration`` of snapshots, coarse-grained. A member whose error
    bits are set leaves at once (status ``failed: ...``). ``on_result(k, result)`` is called
    as each member ``k`` finishes (results as :func:`run_batch`'s, plus ``"wall_time"``: the
    member's share of the batch's wall time while it held its slot). Returns the results in
    member order.

    Once the queue is empty, finished slots step a stale copy until the batch shrinks to its
    live members (rounded up to a multiple of the device count, or fewer members than devices
    on one device). A smaller batch is a new compilation, so it shrinks when the wall time spent
    on idle slots since the last change reaches ``shrink_after`` seconds (None: the wall time
    of the first chunk, which includes its compilation), the rent-or-buy rule: the tail then
    costs at most about twice the better of shrinking at once and never shrinking. Each
    result's ``"batch_size"`` is the batch's size when the member finished. ``slots`` is rounded
    up to a multiple of the device count and down to the number of members.
    """
    spec, cfg = engine.spec, engine.config
    values = np.asarray(values, float).reshape(-1, 3)
    n_members = values.shape[0]
    if n_members == 0:
        return []
    ndev = len(engine.devices)
    slots = max(1, min(int(slots), n_members))
    if ndev > 1:
        slots = int(math.ceil(slots / ndev) * ndev)
    params_all = engine.params(values[:, 0], values[:, 1], values[:, 2])

    def start_of(k):
        s = starts(k) if callable(starts) else (None if starts is None else starts[k])
        return engine.start if s is None else s

    chunk = max(1, int(round(spec.record_interval / cfg.dt)))
    n_frames = max(1, int(round(spec.record_duration / spec.record_interval)))
    queue = list(range(n_members))
    first = [queue.pop(0) if queue else n_members - 1 for _ in range(slots)]
    real = first[:min(slots, n_members)]
    init = [start_of(k) for k in real]
    states = engine.adopt(init + [init[-1]] * (slots - len(real)))  # padding: a stale copy
    states = states._replace(time=jnp.zeros_like(states.time),
                             step=jnp.zeros_like(states.step))
    params = jax.tree_util.tree_map(lambda v: v[np.asarray(first)], params_all)
    slot_member = list(real) + [None] * (slots - len(real))
    t_join = _time.perf_counter()
    book = {k: {"times": [], "series": [], "frames": [], "steady": None, "joined": t_join}
            for k in first}
    results: list = [None] * n_members

    def finish(m, k, err_code):
        b = book.pop(k)
        st = b["steady"]
        res = {"error_code": int(err_code), "steps": int(np.asarray(states.step)[m]),
               "final": b["series"][-1], "frames": len(b["frames"]),
               "times": np.array(b["times"]), "series": np.array(b["series"]),
               "state": jax.tree_util.tree_map(lambda x: np.asarray(x[m]), states),
               "steady_time": float(st.time) if st is not None else float("nan"),
               "steady_drift": float(st.relative_drift) if st is not None else float("nan"),
               "status": _member_status(int(err_code), st is not None and st.steady,
                                        float(np.asarray(states.time)[m]) + cfg.dt),
               "wall_time": (_time.perf_counter() - b["joined"]) / slots,
               "batch_size": slots}
        if not err_code:
            res["profiles"] = coarse_grain_frames(b["frames"], cfg)
        results[k] = res
        if on_result is not None:
            on_result(k, res)

    def join(m, k):
        """Member k takes slot m (its state conformed to the batch's neighbour list)."""
        nonlocal states, params
        new = _conform(engine, start_of(k), states.neighbors, m)
        new = new._replace(time=jnp.zeros_like(new.time), step=jnp.zeros_like(new.step))
        states = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x), states, new)
        params = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x[k]), params, params_all)
        book[k] = {"times": [], "series": [], "frames": [], "steady": None,
                   "joined": _time.perf_counter()}
        slot_member[m] = k

    idle_wall, compile_wall = 0.0, shrink_after
    while any(k is not None for k in slot_member):
        busy = sum(k is not None for k in slot_member)
        t_chunk = _time.perf_counter()
        states, obs = engine.run_chunk(states, params, chunk)
        obs, err = np.asarray(obs), np.asarray(states.error)  # to the host once per chunk
        t_chunk = _time.perf_counter() - t_chunk
        if compile_wall is None:
            compile_wall = t_chunk  # the first chunk: compilation + one chunk of work
        if not queue:
            idle_wall += t_chunk * (slots - busy) / slots
        t_all = np.asarray(states.time, float)
        recording = [m for m, k in enumerate(slot_member)
                     if k is not None and book[k]["steady"] is not None and not err[m]]
        snaps = engine.snapshots(states, params) if recording else None
        for m, k in enumerate(slot_member):
            if k is None:
                continue
            b = book[k]
            t = float(t_all[m])
            b["times"].append(t)
            b["series"].append(obs[m])
            done = False
            if err[m]:
                done = True
            elif b["steady"] is not None:  # recording
                b["frames"].append(jax.tree_util.tree_map(lambda x, m=m: x[m], snaps))
                done = len(b["frames"]) >= n_frames
            elif t + 1e-9 >= spec.t_min:
                st = steady_state(b["times"], np.array(b["series"])[:, 0],
                                  window=spec.steady_window, tolerance=spec.steady_tolerance)
                if st.steady or t >= spec.t_max - 1e-9:
                    b["steady"] = st  # recording starts with the next chunk
            if done:
                finish(m, k, err[m])
                slot_member[m] = None
                if queue:
                    join(m, queue.pop(0))
        if progress is not None:
            progress(sum(r is not None for r in results), n_members,
                     float(max(t_all[m] for m, k in enumerate(slot_member) if k is not None)
                           if any(k is not None for k in slot_member) else t_all.max()))
        live = [m for m, k in enumerate(slot_member) if k is not None]
        size = len(live) if len(live) < ndev else int(math.ceil(len(live) / ndev) * ndev)
        if not queue and live and size < slots and idle_wall >= compile_wall:
            keep = np.asarray(live + [live[-1]] * (size - len(live)))  # padding: a stale copy
            states = jax.tree_util.tree_map(lambda x, keep=keep: x[keep], states)
            params = jax.tree_util.tree_map(lambda x, keep=keep: x[keep], params)
            slot_member = [slot_member[m] for m in live] + [None] * (size - len(live))
            slots, idle_wall = size, 0.0
    return results


def _conform(engine: BatchEngine, state, template, m: int):
    """``state`` on the batch's neighbour list (``template``, slot ``m``): a state made from
    another allocation (other capacity or static metadata, e.g. before a reallocation) is
    rebuilt into it, with its contact history remapped."""
    s = jax.tree_util.tree_map(jnp.asarray, state)
    one = jax.tree_util.tree_map(lambda x: x[m], template)
    if jax.tree_util.tree_structure(s.neighbors) == jax.tree_util.tree_structure(one) and (
            _largest([s.neighbors]) == _largest([one])):
        return s
    return _rebuild_onto(engine.sim.builder, s, one)


def _largest(tables) -> tuple[int, int, int]:
    """(row, reverse, cell) capacities that hold every table of ``tables``."""
    return (max(t.row_capacity for t in tables), max(t.reverse_capacity for t in tables),
            max(t.cell_capacity for t in tables))


def _with_capacity(table, k: int, kr: int, cap: int):
    """A placeholder table with row capacity ``k``, reverse capacity ``kr`` and cell capacity
    ``cap`` (a template for :meth:`snowjax.table.TableBuilder.rebuild`, which reads only its
    capacities)."""
    shape, rshape = (k, table.nbr.shape[-1]), (kr, table.nbr.shape[-1])
    z = jnp.zeros(shape, table.nb_radius.dtype)
    return type(table)(jnp.zeros(shape, jnp.int32), z, z, jnp.zeros(shape, bool),
                       jnp.zeros(rshape, jnp.int32), jnp.zeros(rshape, jnp.int32),
                       jnp.zeros((), bool), table.n_total, cap)


def _rebuild_onto(builder, s, template):
    """State ``s`` on a contact table with the capacities of ``template``, with the contact
    history remapped onto the new slots."""
    nbrs = builder.rebuild(s.position, template)
    hist, _ = remap_table_history(s.neighbors, s.history, nbrs)
    return s._replace(neighbors=nbrs, history=hist, displacement=jnp.zeros_like(s.displacement),
                      band=builder.bands(s.position))


# -- Dataset --------------------------------------------------------------------------------

SCALARS = {
    "error_code": ("1", "State.error bits of the member (0: no error)", np.int32, -1),
    "steps": ("1", "time steps run", np.int32, -1),
    "steady_time": ("s", "time the kinetic energy was declared steady", float, np.nan),
    "flow_height": ("m", "flow height from the coarse-grained profiles", float, np.nan),
    "final_kinetic_energy": ("J m-1", "kinetic energy after the last chunk", float, np.nan),
    "final_mean_velocity": ("m s-1", "mean downslope velocity after the last chunk", float,
                            np.nan),
    "final_bond_count": ("1", "sum of bond states after the last chunk", float, np.nan),
}


def height_grid(spec: RunSpec) -> np.ndarray:
    """Common height grid k 2 r_bar of a sweep, up to twice the packing height [m]."""
    from .coarse_grain import default_grid

    return default_grid(2.0 * spec.config.height + spec.config.r_max, spec.config.r_mean)[0]


def empty_dataset(sw: SweepSpec, sigma_ref: float) -> xr.Dataset:
    from .io import PROFILE_VARS, spec_to_json

    shape = sw.shape
    y = height_grid(sw.base)
    dims = ("eta_a", "eta_f", "mu_g")
    coords = {
        "eta_a": ("eta_a", np.array(sw.eta_a), {"units": "1", "long_name": "aggregation number"}),
        "eta_f": ("eta_f", np.array(sw.eta_f), {"units": "1",
                                                "long_name": "fragmentation number"}),
        "mu_g": ("mu_g", np.array(sw.mu_g), {"units": "1", "long_name": "ground friction"}),
        "height": ("height", y, {"units": "m", "positive": "up",
                                 "long_name": "height above the ground-disk centres"}),
    }
    data = {name: (dims + ("height",), np.full(shape + (y.size,), np.nan),
                   {"units": u, "long_name": ln}) for name, (u, ln) in PROFILE_VARS.items()}
    for name, (u, ln, dt, fill) in SCALARS.items():
        data[name] = (dims, np.full(shape, fill, dtype=dt), {"units": u, "long_name": ln})
    status = np.full(shape, "pending" if sw.points is None else "not-requested", dtype=object)
    for ix in sw.members():
        status[ix] = "pending"
    data["status"] = (dims, status,
                      {"long_name": "member status: pending | complete | not-steady | "
                                    "failed: ... | not-requested"})
    b = sw.base
    attrs = {
        "title": "snowjax sweep", "Conventions": "CF-1.10", "snowjax_version": __version__,
        "history": f"{_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}: "
                   f"snowjax sweep (snowjax {__version__})",
        "snowjax_sweep": sw.key(), "snowjax_spec": spec_to_json(b), "rule": b.rule,
        "width": float(b.width), "sigma_ref_Pa": float(sigma_ref), "seed": int(b.seed),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def _fill(ds: xr.Dataset, ix, res: dict) -> None:
    from .io import PROFILE_VARS

    ds["status"].values[ix] = res["status"]
    ds["error_code"].values[ix] = res["error_code"]
    ds["steps"].values[ix] = res["steps"]
    ds["steady_time"].values[ix] = res["steady_time"]
    ke, vmean, _, bonds, _ = res["final"]
    ds["final_kinetic_energy"].values[ix] = ke
    ds["final_mean_velocity"].values[ix] = vmean
    ds["final_bond_count"].values[ix] = bonds
    prof = res.get("profiles")
    if prof is not None:
        ny = min(ds.sizes["height"], len(prof.height))
        for name in PROFILE_VARS:
            if hasattr(prof, name):
                ds[name].values[ix + (slice(0, ny),)] = np.asarray(getattr(prof, name))[:ny]
        ds["flow_height"].values[ix] = prof.flow_height


def sweep_to_dataset(ds: xr.Dataset) -> xr.Dataset:
    """The Dataset with ``status`` as fixed-width strings (netCDF-safe)."""
    out = ds.copy()
    out["status"] = out["status"].astype(str)
    return out


def _read_existing(path: Path, sw: SweepSpec):
    from .io import read_dataset

    ds = read_dataset(path)
    if ds.attrs.get("snowjax_sweep") != sw.key():
        raise ValueError(f"{path} holds a different sweep (grids or shared spec differ); "
                         "use another --out or delete it")
    ds["status"] = ds["status"].astype(object)
    return ds


def _batch_size(sw: SweepSpec, ndev: int, live: int | None = None) -> int:
    """Members per compiled batch: ``sw.batch_size`` (or ``live``, for a short last batch)
    rounded up to a multiple of the device count."""
    b = int(sw.batch_size) if live is None else int(live)
    return int(math.ceil(b / ndev) * ndev) if ndev > 1 else b


def _batches(sw: SweepSpec, todo: list, ndev: int) -> list[list]:
    size = _batch_size(sw, ndev)
    return [todo[k:k + size] for k in range(0, len(todo), size)]


def _member_values(sw: SweepSpec, ix) -> tuple[float, float, float]:
    a, f, g = ix
    return sw.eta_a[a], sw.eta_f[f], sw.mu_g[g]


def _run_members(engine: BatchEngine, sw: SweepSpec, members: list, tick=None,
                 start=None) -> list[dict]:
    """Run the listed members as one batch (padded with copies of the last one up to a multiple
    of the device count)."""
    live = len(members)
    batch = _batch_size(sw, len(engine.devices), live)
    padded = list(members) + [members[-1]] * (batch - live)
    g = np.array([_member_values(sw, ix) for ix in padded])
    params = engine.params(g[:, 0], g[:, 1], g[:, 2])
    if start is not None:
        start = engine.adopt(list(start) + [start[-1]] * (batch - live))
    return run_batch(engine, params, live, progress=tick, start=start)


def _nearest_done(sw: SweepSpec, ix, done: dict):
    """The finished member nearest to ``ix`` in (log10 eta_a, log10 eta_f, mu_g / 0.2)."""
    if not done:
        return None
    a, f, g = _member_values(sw, ix)

    def dist(jx):
        b, e, h = _member_values(sw, jx)
        return (math.log10(a / b) ** 2 + math.log10(f / e) ** 2 + ((g - h) / 0.2) ** 2, jx)

    return min(dist(jx) for jx in done)[1]


# -- distributed execution (Dask) ------------------------------------------------------------

_WORKER_ENGINES: dict = {}


def _dask_batch(sw: SweepSpec, column: Column, members: list) -> tuple[list, list[dict]]:
    """Run one batch on a Dask worker: the engine (simulator and compiled chunks) is cached in
    the worker process per (shared spec, packing), so later batches reuse the compilation."""
    if jnp.dtype(sw.base.config.dtype) == jnp.float64:
        jax.config.update("jax_enable_x64", True)
    # the packing travels as NumPy arrays and becomes JAX arrays only now, after x64 is on (a
    # float64 array unpickled into a worker without x64 would be truncated to float32)
    column = _tree_to(jnp.asarray, column)
    from .io import spec_to_json

    key = (spec_to_json(sw.base), np.asarray(column.position).tobytes())
    engine = _WORKER_ENGINES.get(key)
    if engine is None:
        _WORKER_ENGINES.clear()
        engine = _WORKER_ENGINES[key] = BatchEngine(column, sw.base)
    results = _run_members(engine, sw, members)
    for r in results:
        r.pop("state", None)  # the driver keeps no states for remote batches
    return members, results


def _tree_to(fn, tree):
    return jax.tree_util.tree_map(lambda x: fn(x) if hasattr(x, "shape") else x, tree)


def _connect(scheduler):
    from distributed import Client

    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(scheduler, timeout="30s"), True
    except OSError as e:
        raise ValueError(f"sweep: cannot reach the Dask scheduler at {scheduler!r} ({e}); "
                         "give a running scheduler's address, e.g. tcp://127.0.0.1:8786") from e


def _remote_batches(sw: SweepSpec, column: Column, batches: list, scheduler):
    """Yield (members, results) as the batches finish on the Dask cluster."""
    from distributed import as_completed

    client, own = _connect(scheduler)
    futures = []
    try:
        col = client.scatter(_tree_to(np.asarray, column), broadcast=True)
        futures = [client.submit(_dask_batch, sw, col, members, pure=False)
                   for members in batches]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        for fut in futures:
            fut.cancel()
        if own:
            client.close()


def run_sweep(sw: SweepSpec, out=None, column: Column | None = None, devices=None,
              progress: bool = False, max_batches: int | None = None, scheduler=None,
              warm_start: bool = False, queue: bool = True) -> xr.Dataset:
    """Run every pending member of ``sw``; with ``out`` the file is rewritten after each batch
    and an existing file of the same sweep is resumed. ``max_batches`` stops early (tests).

    ``scheduler``: None runs the batches in this process, one after the other; a Dask scheduler
    address (``"tcp://host:8786"``) or a ``distributed.Client`` runs them as tasks on that
    cluster (the packing is sent once to every worker; each worker compiles once and keeps its
    engine), and this process merges the results into the file as batches finish, in the same
    Dataset as in-process.

    ``warm_start``: start each member of the second and later batches from the final state of
    the nearest member already finished in this call (in log eta_a, log eta_f, mu_g) instead of
    the common start, which shortens transients between neighbouring members. This *changes
    the start condition*: flows with hysteresis (plug or sheared depending on how they start)
    can settle elsewhere, so it is off by default; ``warm_from`` records each member's source.
    In-process only.

    ``queue`` (in-process; the default): the ``batch_size`` slots are fed as a work queue
    (:func:`run_queue`): each member is recorded after its own steady state and its slot goes
    to the next member, and the file is rewritten as each member finishes; a warm-started
    member starts from the nearest member finished when it takes its slot. ``queue=False``:
    fixed batches (:func:`run_batch`), each running until its slowest member is steady, the
    file rewritten after each batch (what the Dask path does). With the queue,
    ``max_batches`` limits the members to ``max_batches`` x ``batch_size``."""
    from .io import write_dataset

    if warm_start and scheduler is not None:
        raise ValueError("sweep: warm starts need the in-process engine (the states stay in "
                         "this process); drop --warm-start or --scheduler")
    base = sw.base
    if column is None:
        column = build_column(base.config, base.seed)
    engine = BatchEngine(column, base, devices=devices)
    out = Path(out) if out is not None else None
    ds = _read_existing(out, sw) if out is not None and out.exists() else None
    if ds is None:
        ds = empty_dataset(sw, engine.sigma_ref)
    if "warm_from" not in ds:
        ds["warm_from"] = (("eta_a", "eta_f", "mu_g"), np.full(sw.shape, "", dtype=object),
                           {"long_name": "member whose final state this member started from "
                                         "(eta_a, eta_f, mu_g); empty: the common start"})
    else:
        ds["warm_from"] = ds["warm_from"].astype(object)
    todo = [ix for ix in sw.members() if str(ds["status"].values[ix]) not in DONE
            and not str(ds["status"].values[ix]).startswith("failed")]
    batches = _batches(sw, todo, len(engine.devices) if scheduler is None else 1)
    if max_batches is not None:
        batches = batches[:max_batches]
    ds.attrs["scheduler"] = "in-process" if scheduler is None else "dask"
    ds.attrs["warm_start"] = int(bool(warm_start))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(sw.members()), initial=len(sw.members()) - len(todo),
                   unit="member", desc="sweep")
    done_states: dict = {}

    def local():
        for k, members in enumerate(batches):
            def tick(t, label=f"batch {k + 1}/{len(batches)}"):
                if bar is not None:
                    bar.set_postfix_str(f"{label}: t={t:.2f} s")

            start, sources = None, [None] * len(members)
            if warm_start and done_states:
                sources = [_nearest_done(sw, ix, done_states) for ix in members]
                start = [done_states[jx] for jx in sources]
            results = _run_members(engine, sw, members, tick=tick, start=start)
            for ix, jx, res in zip(members, sources, results, strict=True):
                if jx is not None:
                    res["warm_from"] = "{:g}, {:g}, {:g}".format(*_member_values(sw, jx))
                if warm_start and not res["error_code"]:
                    done_states[ix] = res["state"]
            yield members, results

    wall0 = _time.perf_counter()

    def absorb(members, results):
        nonlocal wall0
        for ix, res in zip(members, results, strict=True):
            _fill(ds, ix, res)
            ds["warm_from"].values[ix] = res.get("warm_from", "")
        ds.attrs["wall_time_s"] = float(ds.attrs.get("wall_time_s", 0.0)) + (
            _time.perf_counter() - wall0)
        wall0 = _time.perf_counter()
        ds.attrs["neighbor_reallocations"] = int(engine.reallocations)
        if out is not None:
            write_dataset(sweep_to_dataset(ds), out)
        if bar is not None:
            bar.update(len(members))

    ds.attrs["batching"] = "queue" if scheduler is None and queue else "fixed"
    try:
        if scheduler is None and queue:
            members = [ix for b in batches for ix in b]
            sources: dict = {}

            def start_for(k):
                if not (warm_start and done_states):
                    return None
                jx = sources[k] = _nearest_done(sw, members[k], done_states)
                return done_states[jx]

            def on_result(k, res):
                if k in sources:
                    res["warm_from"] = "{:g}, {:g}, {:g}".format(*_member_values(sw, sources[k]))
                if warm_start and not res["error_code"]:
                    done_states[members[k]] = res["state"]
                absorb([members[k]], [res])

            def tick(done, total, t):
                if bar is not None:
                    bar.set_postfix_str(f"latest member at t={t:.2f} s")

            if members:
                run_queue(engine, np.array([_member_values(sw, ix) for ix in members]),
                          starts=start_for, slots=_batch_size(sw, len(engine.devices)),
                          progress=tick, on_result=on_result)
        else:
            source = (local() if scheduler is None
                      else _remote_batches(sw, column, batches, scheduler))
            for members, results in source:
                absorb(members, results)
    finally:
        if bar is not None:
            bar.close()
    return sweep_to_dataset(ds)
