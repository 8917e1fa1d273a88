"""The batched engine: compiled chunks of steps for B members on one packing.

A batch is a leading axis on every leaf of :class:`snowjax.state.State` and of the parameters,
stepped with ``jit(vmap(step_fn))`` inside one ``lax.scan`` (a plain run is B = 1). Rebuilds of
the contact table are decided per member outside ``vmap`` (a vmapped ``lax.cond`` would
rebuild every member whenever one needs it). A member whose step sets an error bit stays at
its last good state with the bit set; the others go on. A table overflow reallocates one
larger table for the whole batch and redoes the chunk. With several local devices the batch is
split over them with ``shard_map``. The equations are in ``docs/MODEL.md``; the timings in
``docs/PERFORMANCE.md``.
"""

from __future__ import annotations

import copy
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import coarse_grain as cg
from .forces import pair_interactions
from .params import Params, cohesion_from_eta, reference_stress, validate_params
from .rules import make_rule
from .setup import Column, Start, bond_all_contacts, build_column, initial_velocity
from .space import strip
from .spec import RunSpec
from .stability import check_time_step
from .state import ContactHistory, ErrorCode, State, as_array, on_device
from .step import kinetic_energy, needs_rebuild, simulator
from .table import bonded_rows, bonded_rows_of_pairs, remap_table_history

__all__ = ["BatchEngine", "engine_for", "WarmStart", "member_params", "make_params",
           "observe", "snapshot", "stack", "take"]


class WarmStart(NamedTuple):
    """A full particle state to continue a run from (host arrays).

    position [N, 2] m, velocity [N, 2] m s-1, angular_velocity [N] rad s-1, radius [N] m (to
    check that it belongs to the same column), pairs [2, C] pair slots, history: per-slot
    :class:`snowjax.state.ContactHistory` of [C] arrays, time [] s.
    """

    position: np.ndarray
    velocity: np.ndarray
    angular_velocity: np.ndarray
    radius: np.ndarray
    pairs: np.ndarray
    history: ContactHistory
    time: float

    @classmethod
    def of(cls, state, radius) -> WarmStart:
        """The host copy of a simulator State (one member) of a column with disk ``radius``."""
        return cls(position=np.asarray(state.position), velocity=np.asarray(state.velocity),
                   angular_velocity=np.asarray(state.angular_velocity),
                   radius=np.asarray(radius), pairs=np.asarray(state.pairs),
                   history=ContactHistory(*(np.asarray(h) for h in state.pair_history)),
                   time=float(state.time))


def spec_sigma_ref(spec: RunSpec, total_mass: float) -> float:
    """<sigma> [Pa] of ``spec``: its ``sigma_ref``, or the set-up's lithostatic estimate."""
    if spec.sigma_ref is not None:
        return float(spec.sigma_ref)
    return reference_stress(total_mass, spec.config, spec.params)


def make_params(spec: RunSpec, total_mass: float) -> tuple[Params, float]:
    """Params of ``spec`` with F_a and sigma_b from (eta_a, eta_f) through <sigma>, and <sigma>.

    Args:
      spec: the run; total_mass: mass of the flowing disks [kg per m of depth].
    Returns:
      (Params, sigma_ref [Pa]).
    """
    sigma_ref = spec_sigma_ref(spec, total_mass)
    f_a, sigma_b = cohesion_from_eta(spec.eta_a, spec.eta_f, sigma_ref, spec.config.r_mean)
    p = spec.params._replace(bond_force=f_a, bond_strength=sigma_b,
                             ground_friction=spec.ground_friction)
    validate_params(p)
    return p, sigma_ref


def member_params(base: Params, eta_a, eta_f, mu_g, sigma_ref: float, r_mean: float) -> Params:
    """Params with F_a, sigma_b from (eta_a, eta_f) and mu_g; scalars or arrays [B].

    Args:
      base: the other parameters; eta_a, eta_f [-]; mu_g [-]; sigma_ref: <sigma> [Pa];
      r_mean: mean radius [m]. Differentiable in eta_a, eta_f, mu_g.
    """
    f_a, sigma_b = cohesion_from_eta(eta_a, eta_f, sigma_ref, r_mean)
    shape = jnp.shape(f_a)
    p = base._replace(bond_force=f_a, bond_strength=sigma_b, ground_friction=mu_g)
    return Params(*(jnp.broadcast_to(jnp.asarray(v), shape) for v in p))


def observe(state: State, system) -> tuple:
    """(kinetic energy [J/m], mean v_x [m/s], max v_x [m/s], bonds, contacts) of one State.

    Bonds and contacts count each pair once. Jit-able.
    """
    m = jnp.where(system.mobile, system.mass, 0.0)
    vx = state.velocity[:, 0]
    n = state.position.shape[0]
    valid = state.pairs[0] < n
    h = state.pair_history
    return (
        kinetic_energy(state, system),
        jnp.sum(m * vx) / jnp.sum(m),
        jnp.max(jnp.where(system.mobile, vx, -jnp.inf)),
        jnp.sum(jnp.where(valid, h.bond, 0.0)),
        jnp.sum(valid & (h.shear != 0)),
    )


def snapshot(state, system, params, config, rule) -> cg.Snapshot:
    """A coarse-graining snapshot of ``state`` (forces as seen by the next step)."""
    pairs = state.pairs
    res = pair_interactions(state.position, state.velocity, state.angular_velocity,
                            state.pair_history, pairs, system, params, config, rule,
                            strip(config.length).displacement)
    return cg.Snapshot(
        positions=state.position, velocities=state.velocity, masses=system.mass,
        radii=system.radius, pair_i=pairs[0], pair_j=pairs[1], force=res.force,
        branch=res.branch, active=res.active, bonded=res.history.bond, mobile=system.mobile,
    )


def stack(trees):
    """Stack PyTrees of concrete arrays along a new leading (batch) axis.

    Stacked on the host and put on the device once per leaf: an eager ``jnp.stack`` compiles
    one small program per leaf shape and count, in every process (docs/PERFORMANCE.md).
    """
    return jax.tree_util.tree_map(lambda *xs: on_device(np.stack([np.asarray(x) for x in xs])),
                                  *trees)


def take(tree, index):
    """``tree``'s leaves at ``index`` along their leading axis, as host arrays (no compiled
    gather per leaf shape); ``index`` an int or an integer array. An int gives read-only views
    (numpy scalars for 1-D leaves); a leaf on a device is copied to the host whole first."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[index], tree)


def _select(flag, a, b):
    """Per-member select between two batched PyTrees (flag [B])."""

    def sel(x, y):
        f = flag.reshape(flag.shape + (1,) * (x.ndim - 1))
        return jnp.where(f, x, y)

    return jax.tree_util.tree_map(sel, a, b)


class BatchEngine:
    """Compiled batched chunks on one packing.

    Args:
      column: the packed column (:func:`snowjax.setup.build_column`), or None with ``sim``.
      spec: the base run: config, rule, width, the Table 1 values and the common start.
      devices: JAX devices to split batches over (default: all local devices).
      sim: a :class:`snowjax.step.Simulator` to drive instead of a column's (lower level).

    Example::

        engine = BatchEngine(build_column(cfg, 0), spec)
        states, obs = engine.run_chunk(engine.init(4), engine.params(a, f, g), 1000)
    """

    def __init__(self, column: Column | None, spec: RunSpec | None = None, devices=None,
                 sim=None):
        if column is None and sim is None:
            raise ValueError("BatchEngine needs a column or a simulator")
        self.spec, self.column = spec, column
        if sim is None:
            cfg = spec.config
            self.system = column.system
            self.rule = make_rule(spec.rule, spec.width)
        else:
            cfg, self.system, self.rule = sim.config, sim.system, sim.rule
        self.config = cfg
        self.sim = simulator(self.system, cfg, self.rule, auto_rebuild=False)
        self.devices = list(devices) if devices is not None else jax.devices()
        self.dtype = jnp.dtype(cfg.dtype)
        self.extra_capacity = 0
        self.reallocations = 0
        self.chunk_wall = 0.0  # s spent in run_chunk, all calls (the stepping of a rollout)
        self._chunks: dict = {}
        rule, system = self.rule, self.system
        self._snap = jax.jit(jax.vmap(lambda s, p: snapshot(s, system, p.at(s.time), cfg, rule)))
        self.start = None
        if column is not None:
            self._retarget(spec)

    def _retarget(self, spec: RunSpec) -> None:
        self.spec = spec
        self.total_mass = float(jnp.sum(jnp.where(self.system.mobile, self.system.mass, 0.0)))
        self.sigma_ref = spec_sigma_ref(spec, self.total_mass)
        if getattr(self, "_table", None) is None:
            self._table = self.sim.builder.allocate(as_array(self.column.position, self.dtype))
        self.start = self.start_state(spec.start)

    def with_spec(self, spec: RunSpec) -> BatchEngine:
        """This engine (compiled chunks shared) with another base run on the same set-up."""
        other = copy.copy(self)
        other._retarget(spec)
        return other

    # -- parameters ---------------------------------------------------------------------------
    def params(self, eta_a, eta_f, mu_g) -> Params:
        """Batched Params [B] of members (eta_a, eta_f, mu_g), each validated."""
        p = member_params(self.spec.params, jnp.asarray(eta_a, self.dtype),
                          jnp.asarray(eta_f, self.dtype), jnp.asarray(mu_g, self.dtype),
                          self.sigma_ref, self.config.r_mean)
        for k in range(int(jnp.size(p.bond_force))):
            one = Params(*(float(np.ravel(v)[k]) for v in p))
            validate_params(one)
            check_time_step(self.config, one)
        return p.astype(self.dtype)

    # -- states -------------------------------------------------------------------------------
    def start_state(self, start: Start) -> State:
        """The State of the packed column with the start option ``start``."""
        col, cfg = self.column, self.config
        vel = initial_velocity(col.position, np.asarray(self.system.mobile), start, cfg)
        st = self.sim.init_fn(col.position, vel, neighbors=self._table)
        if start.bonded:
            st = bond_all_contacts(st, self.system, cfg.length)
        return st

    def warm_state(self, ws: WarmStart) -> State:
        """A State holding the warm start ``ws`` (its history remapped onto this table)."""
        from .neighbors import remap_history

        radius = np.asarray(self.system.radius)
        if np.shape(ws.radius) != radius.shape or not np.allclose(ws.radius, radius):
            raise ValueError("warm start does not belong to this column: its radii differ from "
                             f"the packing ({np.shape(ws.radius)} disks vs {radius.shape})")
        position = as_array(ws.position, self.dtype)
        builder = self.sim.builder
        bonded = bonded_rows_of_pairs(ws.pairs, ws.history.bond, builder.n_rows,
                                      builder.n_total)
        nbrs = builder.rebuild(position, self._table, bonded)  # compiled per bonded-row shape
        if bool(nbrs.did_buffer_overflow):
            nbrs = builder.allocate(position, bonded=bonded)
        state = self.sim.init_fn(position, ws.velocity, ws.angular_velocity, neighbors=nbrs)
        old = ContactHistory(*(as_array(h, self.dtype) for h in ws.history))
        flat, err = remap_history(on_device(np.asarray(ws.pairs)), old, state.neighbors.idx,
                                  int(radius.shape[0]))
        if int(err) != 0:
            raise ValueError("warm start: a bonded pair of the warm state is missing from the "
                             "new contact table")
        history = ContactHistory(*(on_device(np.asarray(h).reshape(state.neighbors.nbr.shape))
                                   for h in flat))
        step = int(round(float(ws.time) / self.config.dt))
        return state._replace(history=history, time=jnp.asarray(step * self.config.dt,
                                                                self.dtype),
                              step=jnp.asarray(step, jnp.int32))

    def init(self, batch: int):
        """``batch`` copies of the common start."""
        return stack([self.start] * batch)

    def adopt(self, states: list):
        """Stack member States (host or device arrays) onto one table size: members whose
        table is smaller than the largest are rebuilt into a table of that size."""
        caps = _largest([s.neighbors for s in states])
        template = _with_capacity(on_device(states[0].neighbors), *caps)
        out = []
        for s in states:
            s = on_device(s)
            same = _largest([s.neighbors]) == caps
            out.append(s if same else _rebuild_onto(self.sim.builder, s, template))
        return stack(out)

    def conform(self, state, states, m: int):
        """``state`` on the table of slot ``m`` of the batch ``states`` (rebuilt into it, with
        its history remapped, when it comes from another table size)."""
        s = on_device(state)
        one = jax.tree_util.tree_map(lambda x: x[m], states.neighbors)
        if jax.tree_util.tree_structure(s.neighbors) == jax.tree_util.tree_structure(one) and (
                _largest([s.neighbors]) == _largest([one])):
            return s
        return _rebuild_onto(self.sim.builder, s, one)

    # -- chunks -------------------------------------------------------------------------------
    def _mesh(self, batch: int):
        n = len(self.devices)
        if n > 1 and batch % n == 0:
            return jax.sharding.Mesh(np.array(self.devices), ("batch",))
        return None

    def _chunk_fn(self, n_steps: int, batch: int, guard: bool = True):
        key = (n_steps, batch, guard)
        if key in self._chunks:
            return self._chunks[key]
        sim, system = self.sim, self.system
        step = jax.vmap(sim.step_fn, in_axes=(0, 0, None))  # an unbatched barrier token
        need_fn = jax.vmap(lambda s: needs_rebuild(s, sim))

        def rebuild(states, need):
            def body(c):
                s, left = c
                m = jnp.argmax(left)
                one = sim.rebuild_fn(jax.tree_util.tree_map(lambda x: x[m], s))
                s = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x), s, one)
                return s, left.at[m].set(False)

            return jax.lax.while_loop(lambda c: jnp.any(c[1]), body, (states, need))[0]

        def obs(s):
            return jnp.stack([jnp.asarray(x, s.position.dtype) for x in observe(s, system)])

        def chunk(states, params):
            def body(s, k):
                new = step(rebuild(s, need_fn(s) & (s.error == 0)), params, k)
                if guard:
                    # a failing member stays at its last good state: before this step's
                    # rebuild, whose remap may have dropped the bonds the failure broke loose
                    new = _select(new.error == 0, new, s)._replace(error=new.error)
                return new, None

            states, _ = jax.lax.scan(body, states, jnp.arange(n_steps, dtype=jnp.int32))
            return states, jax.vmap(obs)(states)

        mesh = self._mesh(batch)
        if mesh is not None:
            spec = jax.sharding.PartitionSpec("batch")
            chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(spec, spec),
                                  out_specs=(spec, spec), check_vma=False)
        fn = jax.jit(chunk)
        self._chunks[key] = fn
        return fn

    def reallocate(self, states):
        """One larger table for the batch, from the member with the most pairs (host)."""
        self.extra_capacity += 1
        self.reallocations += 1
        builder = self.sim.builder
        pos = np.asarray(states.position)
        bonded = jax.jit(jax.vmap(lambda s: bonded_rows(s.neighbors, s.history.bond)))(states)
        tables = [builder.allocate(jnp.asarray(pos[m]), extra_capacity=self.extra_capacity,
                                   bonded=bonded[m]) for m in range(pos.shape[0])]
        best = builder.rebuild(jnp.asarray(pos[0]), _with_capacity(tables[0], *_largest(tables)))

        def one(s):
            s = _rebuild_onto(builder, s, best)
            return s._replace(error=(s.error & ~ErrorCode.NEIGHBOR_OVERFLOW).astype(jnp.int32))

        return jax.jit(jax.vmap(one))(states)

    def run_chunk(self, states, params, n_steps: int, max_reallocations: int = 8):
        """``n_steps`` steps of every member: (states [B], observables [B, 5] on the host)."""
        t0 = time.perf_counter()
        try:
            return self._run_chunk(states, params, n_steps, max_reallocations)
        finally:
            self.chunk_wall += time.perf_counter() - t0

    def _run_chunk(self, states, params, n_steps: int, max_reallocations: int):
        batch = int(states.position.shape[0])
        good = states
        while True:
            # A chunk whose members all start clean runs without the per-step select that
            # freezes a failing member (a fifth of a step's cost). If a member fails in it,
            # the chunk is replayed from the same start with the select.
            clean = not np.any(np.asarray(good.error))
            new, obs = self._chunk_fn(n_steps, batch, guard=not clean)(good, params)
            err = np.asarray(new.error)
            if clean and np.any(err):
                new, obs = self._chunk_fn(n_steps, batch, guard=True)(good, params)
                err = np.asarray(new.error)
            fresh = (err & ErrorCode.NEIGHBOR_OVERFLOW) & ~(np.asarray(good.error)
                                                             & ErrorCode.NEIGHBOR_OVERFLOW)
            if np.any(fresh) and self.reallocations < max_reallocations:
                good = self.reallocate(good)
                continue
            return new, np.asarray(obs, dtype=float)

    def snapshots(self, states, params):
        """Batched coarse-graining snapshots of ``states``."""
        return self._snap(states, params)


@functools.lru_cache(maxsize=4)
def _cached(config, seed: int, rule: str, width: float, devices) -> BatchEngine:
    column = build_column(config, seed)
    spec = RunSpec(config=config, seed=seed, rule=rule, width=width)
    return BatchEngine(column, spec, devices=None if devices is None else list(devices))


def engine_for(spec: RunSpec, devices=None) -> BatchEngine:
    """The engine of ``spec``'s set-up (packing and compilation cached per config, seed, rule
    and width), with ``spec`` as its base run."""
    key = None if devices is None else tuple(devices)
    return _cached(spec.config, int(spec.seed), spec.rule, float(spec.width), key).with_spec(spec)


def _largest(tables) -> tuple[int, int, int]:
    """(row, reverse, cell) capacities that hold every table of ``tables``."""
    return (max(t.row_capacity for t in tables), max(t.reverse_capacity for t in tables),
            max(t.cell_capacity for t in tables))


def _with_capacity(table, k: int, kr: int, cap: int):
    """A placeholder table with the given row, reverse and cell capacities (a template for
    :meth:`snowjax.table.TableBuilder.rebuild`, which reads only its capacities)."""
    shape, rshape = (k, table.nbr.shape[-1]), (kr, table.nbr.shape[-1])
    z = np.zeros(shape, table.nb_radius.dtype)  # host zeros: only their shapes are read
    return type(table)(np.zeros(shape, np.int32), z, z, np.zeros(shape, bool),
                       np.zeros(rshape, np.int32), np.zeros(rshape, np.int32),
                       np.zeros((), bool), table.n_total, cap)


def _rebuild_onto(builder, s, template):
    """State ``s`` on a table with the capacities of ``template``, its history remapped (a
    bonded pair that finds no room sets ``BOND_LOST``)."""
    nbrs = builder.rebuild(s.position, template, bonded_rows(s.neighbors, s.history.bond))
    hist, err = remap_table_history(s.neighbors, s.history, nbrs)
    return s._replace(neighbors=nbrs, history=hist, displacement=jnp.zeros_like(s.displacement),
                      criterion=jnp.zeros_like(s.criterion), band=builder.bands(s.position),
                      error=(s.error | err).astype(jnp.int32))
