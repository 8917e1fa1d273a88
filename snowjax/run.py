"""One simulation end to end: set-up, transient to steady state, recording, coarse-graining.

``run(spec)`` follows the paper's procedure: start the flow, wait until the kinetic energy is
steady (:func:`snowjax.rollout.steady_state`, checked every ``record_interval``), then record a
snapshot every 0.1 s for 10 s and coarse-grain them into profiles. Progress is shown with tqdm
(simulated time, steps per second, kinetic energy). Ctrl-C stops the run between chunks and
returns what was done so far with ``status = "interrupted"``.

Options for studies built on single runs (all keyword-only, all off by default):

* ``schedule``: parameters that change in time (anything with ``.at(t)`` and ``.astype``, e.g.
  :class:`snowjax.params.LinearRamp`) instead of the constant parameters derived from the spec;
  ``RunResult.params`` still holds the spec's parameters.
* ``warm_start``: continue from a :class:`WarmStart` (``RunResult.final_state`` of an earlier run
  on the same column) instead of the spec's start options; simulated time continues from the
  warm state's time, and ``t_min`` / ``t_max`` count from there.
* ``on_chunk``: a callback ``f(ChunkEvent)`` after every chunk of ``record_interval`` (time
  series, snapshots or profiles through time).

The packed column, the simulator and its compiled chunks are cached per (config, seed, rule),
so a series of runs on the same set-up packs and compiles once (the packing is seeded, so the
results are the same as without the cache).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time as _time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from . import coarse_grain as cg
from .forces import pair_interactions
from .neighbors import remap_history
from .params import Config, Params, cohesion_from_eta, reference_stress, validate_params
from .rollout import Runner, steady_state
from .rules import make_rule
from .setup import Start, bond_all_contacts, build_column, initial_velocity
from .space import strip
from .stability import check_time_step
from .state import ContactHistory
from .step import simulator

__all__ = ["RunSpec", "RunResult", "run", "make_params", "snapshot", "WarmStart", "ChunkEvent"]


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run (all of it is written into the result file).

    eta_a, eta_f in (0, inf); ground_friction mu_g in [0, 1]; times in s.
    """

    eta_a: float = 0.1
    eta_f: float = 10.0
    ground_friction: float = 0.5
    start: Start = Start(v_ini=1.0)
    seed: int = 0
    config: Config = Config()
    rule: str = "exact"
    width: float = 0.05
    t_min: float = 10.0
    t_max: float = 150.0
    record_interval: float = 0.1
    record_duration: float = 10.0
    steady_window: float = 10.0
    steady_tolerance: float = 0.03
    name: str = "custom"
    params: Params = Params()  # other Table 1 values; F_a, sigma_b, mu_g come from the fields

    def __post_init__(self):
        from .params import ParameterError

        for nm in ("eta_a", "eta_f"):
            v = getattr(self, nm)
            if not (v > 0 and math.isfinite(v)):
                raise ParameterError(f"{nm} must be in (0, inf), got {v}")
        if not 0.0 <= self.ground_friction <= 1.0:
            raise ParameterError(
                f"ground friction mu_g must be in [0, 1], got {self.ground_friction}")
        for nm in ("record_interval", "record_duration", "t_max"):
            if not getattr(self, nm) > 0:
                raise ParameterError(f"{nm} must be > 0 s, got {getattr(self, nm)}")
        if self.t_min < 0 or self.t_min > self.t_max:
            raise ParameterError(f"t_min must be in [0, t_max={self.t_max}], got {self.t_min}")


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


class ChunkEvent(NamedTuple):
    """What ``run(..., on_chunk=f)`` passes to ``f`` after every chunk."""

    phase: str  # "transient" | "recording"
    observation: Any  # snowjax.rollout.Observation
    state: Any  # snowjax.state.State after the chunk
    params: Params  # parameters in force at the end of the chunk
    system: Any
    config: Config
    rule: Any


@dataclasses.dataclass
class RunResult:
    spec: RunSpec
    sigma_ref: float
    params: Params
    times: np.ndarray
    kinetic_energy: np.ndarray
    mean_velocity: np.ndarray
    max_velocity: np.ndarray
    bonds: np.ndarray
    contacts: np.ndarray
    profiles: Any  # coarse-grained profiles (None if nothing was recorded)
    status: str  # "complete" | "not-steady" | "interrupted"
    steady_time: float
    steady_drift: float
    wall_time: float
    steps: int
    n_mobile: int
    packing_volume_fraction: float
    final_position: np.ndarray
    final_radius: np.ndarray
    final_mobile: np.ndarray
    final_pairs: np.ndarray
    final_bond: np.ndarray
    reallocations: int = 0
    frames: int = 0
    final_state: WarmStart | None = None  # to continue from: run(spec, warm_start=...)


def make_params(spec: RunSpec, total_mass: float) -> tuple[Params, float]:
    """Params with F_a and sigma_b from (eta_a, eta_f) through <sigma> of the set-up."""
    sigma_ref = reference_stress(total_mass, spec.config, spec.params)
    f_a, sigma_b = cohesion_from_eta(spec.eta_a, spec.eta_f, sigma_ref, spec.config.r_mean)
    p = spec.params._replace(bond_force=f_a, bond_strength=sigma_b,
                             ground_friction=spec.ground_friction)
    validate_params(p)
    return p, sigma_ref


def snapshot(state, system, params, config, rule):
    """A coarse-graining snapshot of the current state (forces as seen by the next step)."""
    space = strip(config.length)
    pairs = state.pairs
    res = pair_interactions(state.position, state.velocity, state.angular_velocity,
                            state.pair_history, pairs, system, params, config, rule,
                            space.displacement)
    return cg.Snapshot(
        positions=state.position, velocities=state.velocity, masses=system.mass,
        radii=system.radius, pair_i=pairs[0], pair_j=pairs[1], force=res.force,
        branch=res.branch, active=res.active, bonded=res.history.bond, mobile=system.mobile,
    )


class ProfileSet(NamedTuple):
    """Profiles on ``height`` [m] named as in the result Dataset (see :mod:`snowjax.io`)."""

    height: np.ndarray
    velocity: np.ndarray
    velocity_std: np.ndarray
    velocity_y: np.ndarray
    density: np.ndarray
    volume_fraction: np.ndarray
    pressure: np.ndarray
    contact_pressure: np.ndarray
    kinetic_pressure: np.ndarray
    stress_xx: np.ndarray
    stress_xy: np.ndarray
    stress_yy: np.ndarray
    bond_fraction: np.ndarray
    bond_density: np.ndarray
    flow_height: float


def _same_pair_count(frames):
    """Frames padded to one pair count with empty slots (index N, inactive): a reallocation
    of the contact table during the recording makes later frames longer."""
    c = max(int(np.shape(f.pair_i)[-1]) for f in frames)
    out = []
    for f in frames:
        pad = c - int(np.shape(f.pair_i)[-1])
        if pad == 0:
            out.append(f)
            continue
        n = int(np.shape(f.positions)[0])

        def grow(x, fill, pad=pad):
            x = jnp.asarray(x)
            return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])

        out.append(f._replace(pair_i=grow(f.pair_i, n), pair_j=grow(f.pair_j, n),
                              force=grow(f.force, 0), branch=grow(f.branch, 0),
                              active=grow(f.active, False), bonded=grow(f.bonded, 0)))
    return out


def coarse_grain_frames(frames, cfg: Config) -> ProfileSet:
    """The paper's averaging: Lucy kernel h = 1.2 r_bar on a 2 r_bar grid, mean over x and t.

    Velocity, stress, pressure and bonds use the paper's 2D grid; density and volume fraction
    use the mass-conserving cell average (see the comment below).
    """
    import jax

    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *_same_pair_count(frames))
    top = float(jnp.max(stacked.positions[..., 1])) + cfg.r_max
    y_grid, dx, h = cg.default_grid(top, cfg.r_mean)
    pr = cg.profiles(stacked, cfg.length, y_grid, dx, h)
    # Density and volume fraction from the mass-conserving variant (kernel averaged exactly over
    # x and over each y cell): point samples of a kernel narrower than the grid spacing alias
    # the layering next to the ground (the 2D-grid volume fraction exceeded 1 there).
    cons = cg.profiles(stacked, cfg.length, y_grid, dx, h, x_averaged=True, y_binned=True)
    a = lambda x: np.asarray(x, dtype=float)  # noqa: E731
    st = a(pr.stress)
    return ProfileSet(
        height=a(pr.y), velocity=a(pr.velocity_x), velocity_std=a(pr.velocity_x_std),
        velocity_y=a(pr.velocity_y), density=a(cons.density),
        volume_fraction=a(cons.volume_fraction), pressure=a(pr.pressure),
        contact_pressure=a(pr.contact_pressure), kinetic_pressure=a(pr.kinetic_pressure),
        stress_xx=st[..., 0, 0], stress_xy=st[..., 0, 1], stress_yy=st[..., 1, 1],
        bond_fraction=a(pr.bond_fraction), bond_density=a(pr.bond_density),
        flow_height=float(pr.flow_height),
    )


class _Engine(NamedTuple):
    column: Any
    sim: Any
    rule: Any
    chunks: dict  # chunk length -> compiled chunk, shared by every Runner on this simulator
    snapshot: Callable  # jitted (state, params) -> cg.Snapshot
    neighbors: Any  # the list allocated for the packed column


@functools.lru_cache(maxsize=4)
def _engine(cfg: Config, seed: int, rule_name: str, width: float) -> _Engine:
    """Packed column, simulator and compiled functions for one set-up (cached)."""
    import jax

    column = build_column(cfg, seed)
    rule = make_rule(rule_name, width)
    sim = simulator(column.system, cfg, rule)
    snap = jax.jit(lambda state, p: snapshot(state, column.system, p, cfg, rule))
    # One allocation reused by every run: jax-md's NeighborList carries allocation-specific
    # functions as static PyTree metadata, so a fresh allocation would recompile every chunk.
    nbrs = sim.builder.allocate(jnp.asarray(column.position, jnp.dtype(cfg.dtype)))
    return _Engine(column, sim, rule, {}, snap, nbrs)


def warm_state(sim, ws: WarmStart, system, cfg: Config, engine_neighbors):
    """A State on ``sim`` holding the warm start (history remapped onto a fresh list)."""
    radius = np.asarray(system.radius)
    if np.shape(ws.radius) != radius.shape or not np.allclose(ws.radius, radius):
        raise ValueError("warm_start does not belong to this column: its radii differ from the "
                         f"packing of the spec's (config, seed) ({np.shape(ws.radius)} disks vs "
                         f"{radius.shape})")
    dtype = jnp.dtype(cfg.dtype)
    position = jnp.asarray(ws.position, dtype)
    nbrs = sim.builder.rebuild(position, engine_neighbors)  # same capacity, no recompile
    if bool(nbrs.did_buffer_overflow):
        nbrs = sim.builder.allocate(position)
    state = sim.init_fn(position, ws.velocity, ws.angular_velocity, neighbors=nbrs)
    old = ContactHistory(*(jnp.asarray(h, dtype) for h in ws.history))
    n = int(radius.shape[0])
    flat, err = remap_history(jnp.asarray(ws.pairs), old, state.neighbors.idx, n)
    history = ContactHistory(*(h.reshape(state.neighbors.nbr.shape) for h in flat))
    if int(err) != 0:
        raise ValueError("warm_start: a bonded pair of the warm state is missing from the new "
                         "neighbour list")
    step = int(round(float(ws.time) / cfg.dt))
    return state._replace(history=history, time=jnp.asarray(step * cfg.dt, dtype),
                          step=jnp.asarray(step, jnp.int32))


def run(spec: RunSpec, progress: bool = True, *, schedule=None,
        warm_start: WarmStart | None = None,
        on_chunk: Callable[[ChunkEvent], None] | None = None) -> RunResult:
    """Run ``spec`` (see the module docstring for ``schedule``, ``warm_start``, ``on_chunk``)."""
    cfg = spec.config
    wall0 = _time.perf_counter()
    engine = _engine(cfg, int(spec.seed), spec.rule, float(spec.width))
    column, sim, rule = engine.column, engine.sim, engine.rule
    system = column.system
    total_mass = float(jnp.sum(jnp.where(system.mobile, system.mass, 0.0)))
    params, sigma_ref = make_params(spec, total_mass)
    check_time_step(cfg, params)
    if warm_start is not None:
        state = warm_state(sim, warm_start, system, cfg, engine.neighbors)
    else:
        vel = initial_velocity(column.position, np.asarray(system.mobile), spec.start, cfg)
        state = sim.init_fn(column.position, vel, neighbors=engine.neighbors)
        if spec.start.bonded:
            state = bond_all_contacts(state, system, cfg.length)
    dtype = jnp.dtype(cfg.dtype)
    p = params.astype(dtype) if schedule is None else schedule.astype(dtype)
    if schedule is not None:
        check_time_step(cfg, schedule.at(float(state.time)))
    chunk = max(1, int(round(spec.record_interval / cfg.dt)))
    runner = Runner(sim, p, state, chunk_steps=chunk)
    runner._chunks = engine.chunks  # compiled chunks are shared between runs on one simulator
    t_start = runner.time

    def notify(phase, o):
        if on_chunk is not None:
            on_chunk(ChunkEvent(phase, o, runner.state, p.at(runner.state.time), system, cfg,
                                rule))

    obs_hist: list = []
    frames: list = []
    status = "not-steady"
    steady = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=None, unit="s", desc=f"{spec.name}: transient", bar_format=(
            "{desc} t={n:.1f} s [{elapsed}] {postfix}"))
    steps0, t_wall = runner.step, _time.perf_counter()
    try:
        # transient: until the kinetic energy is steady (or t_max)
        while runner.time - t_start < spec.t_max - 1e-9:
            o = runner.run_chunk()
            obs_hist.append(o)
            notify("transient", o)
            if bar is not None:
                now = _time.perf_counter()
                rate = (runner.step - steps0) / max(now - t_wall, 1e-9)
                bar.n = o.time
                bar.set_postfix_str(f"{rate:,.0f} steps/s, KE={o.kinetic_energy:.4g} J/m, "
                                    f"<v>={o.mean_velocity:.3g} m/s, bonds={o.bonds:.0f}")
            if runner.time - t_start + 1e-9 >= spec.t_min:
                steady = steady_state([x.time for x in obs_hist],
                                      [x.kinetic_energy for x in obs_hist],
                                      window=spec.steady_window, tolerance=spec.steady_tolerance)
                if steady.steady:
                    break
        status = "complete" if steady is not None and steady.steady else "not-steady"
        # recording: a snapshot every record_interval for record_duration
        if bar is not None:
            bar.set_description(f"{spec.name}: recording")
        n_frames = max(1, int(round(spec.record_duration / spec.record_interval)))
        for _ in range(n_frames):
            o = runner.run_chunk()
            obs_hist.append(o)
            notify("recording", o)
            frames.append(engine.snapshot(runner.state, p.at(runner.state.time)))
            if bar is not None:
                bar.n = o.time
                bar.set_postfix_str(f"frame {len(frames)}/{n_frames}, KE={o.kinetic_energy:.4g}")
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        if bar is not None:
            bar.close()

    profiles = None
    if frames:
        profiles = coarse_grain_frames(frames, cfg)
    st = runner.state
    def arr(field):
        return np.array([getattr(x, field) for x in obs_hist], dtype=float)

    return RunResult(
        spec=spec, sigma_ref=sigma_ref, params=params, times=arr("time"),
        kinetic_energy=arr("kinetic_energy"), mean_velocity=arr("mean_velocity"),
        max_velocity=arr("max_velocity"), bonds=arr("bonds"), contacts=arr("contacts"),
        profiles=profiles, status=status,
        steady_time=float(steady.time) if steady is not None else float("nan"),
        steady_drift=float(steady.relative_drift) if steady is not None else float("nan"),
        wall_time=_time.perf_counter() - wall0, steps=runner.step, n_mobile=column.n_mobile,
        packing_volume_fraction=column.packing_volume_fraction,
        final_position=np.asarray(st.position), final_radius=np.asarray(system.radius),
        final_mobile=np.asarray(system.mobile), final_pairs=np.asarray(st.pairs),
        final_bond=np.asarray(st.pair_history.bond), reallocations=runner.reallocations,
        frames=len(frames),
        final_state=WarmStart.of(st, system.radius),
    )
