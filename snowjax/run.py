"""One simulation end to end: set-up, transient to steady state, recording, coarse-graining.

``run(spec)`` follows the paper's procedure: start the flow, wait until the kinetic energy is
steady (:func:`snowjax.rollout.steady_state`, checked every ``record_interval``), then record a
snapshot every 0.1 s for 10 s and coarse-grain them into profiles. Progress is shown with tqdm
(simulated time, steps per second, kinetic energy). Ctrl-C stops the run between chunks and
returns what was done so far with ``status = "interrupted"``.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from . import coarse_grain as cg
from .forces import pair_interactions
from .params import Config, Params, cohesion_from_eta, reference_stress, validate_params
from .rollout import Runner, steady_state
from .rules import make_rule
from .setup import Start, bond_all_contacts, build_column, initial_velocity
from .space import strip
from .stability import check_time_step
from .step import simulator

__all__ = ["RunSpec", "RunResult", "run", "make_params", "snapshot"]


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
            raise ParameterError(f"ground friction mu_g must be in [0, 1], got {self.ground_friction}")
        for nm in ("record_interval", "record_duration", "t_max"):
            if not getattr(self, nm) > 0:
                raise ParameterError(f"{nm} must be > 0 s, got {getattr(self, nm)}")
        if self.t_min < 0 or self.t_min > self.t_max:
            raise ParameterError(f"t_min must be in [0, t_max={self.t_max}], got {self.t_min}")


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
    res = pair_interactions(state.position, state.velocity, state.angular_velocity,
                            state.history, state.neighbors.idx, system, params, config, rule,
                            space.displacement)
    pairs = state.neighbors.idx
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


def coarse_grain_frames(frames, cfg: Config) -> ProfileSet:
    """The paper's averaging: Lucy kernel h = 1.2 r_bar on a 2 r_bar grid, mean over x and t."""
    import jax

    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)
    top = float(jnp.max(stacked.positions[..., 1])) + cfg.r_max
    y_grid, dx, h = cg.default_grid(top, cfg.r_mean)
    pr = cg.profiles(stacked, cfg.length, y_grid, dx, h)
    a = lambda x: np.asarray(x, dtype=float)  # noqa: E731
    st = a(pr.stress)
    return ProfileSet(
        height=a(pr.y), velocity=a(pr.velocity_x), velocity_std=a(pr.velocity_x_std),
        velocity_y=a(pr.velocity_y), density=a(pr.density),
        volume_fraction=a(pr.volume_fraction), pressure=a(pr.pressure),
        contact_pressure=a(pr.contact_pressure), kinetic_pressure=a(pr.kinetic_pressure),
        stress_xx=st[..., 0, 0], stress_xy=st[..., 0, 1], stress_yy=st[..., 1, 1],
        bond_fraction=a(pr.bond_fraction), bond_density=a(pr.bond_density),
        flow_height=float(pr.flow_height),
    )


def run(spec: RunSpec, progress: bool = True) -> RunResult:
    cfg = spec.config
    wall0 = _time.perf_counter()
    column = build_column(cfg, spec.seed)
    system = column.system
    total_mass = float(jnp.sum(jnp.where(system.mobile, system.mass, 0.0)))
    params, sigma_ref = make_params(spec, total_mass)
    check_time_step(cfg, params)
    rule = make_rule(spec.rule, spec.width)
    sim = simulator(system, cfg, rule)
    vel = initial_velocity(column.position, np.asarray(system.mobile), spec.start, cfg)
    state = sim.init_fn(column.position, vel)
    if spec.start.bonded:
        state = bond_all_contacts(state, system, cfg.length)
    dtype = jnp.dtype(cfg.dtype)
    p = params.astype(dtype)
    chunk = max(1, int(round(spec.record_interval / cfg.dt)))
    runner = Runner(sim, p, state, chunk_steps=chunk)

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
        while runner.time < spec.t_max - 1e-9:
            o = runner.run_chunk()
            obs_hist.append(o)
            if bar is not None:
                now = _time.perf_counter()
                rate = (runner.step - steps0) / max(now - t_wall, 1e-9)
                bar.n = o.time
                bar.set_postfix_str(f"{rate:,.0f} steps/s, KE={o.kinetic_energy:.4g} J/m, "
                                    f"<v>={o.mean_velocity:.3g} m/s, bonds={o.bonds:.0f}")
            if runner.time + 1e-9 >= spec.t_min:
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
            frames.append(snapshot(runner.state, system, p, cfg, rule))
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
    arr = (lambda f: np.array([getattr(x, f) for x in obs_hist], dtype=float))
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
        final_mobile=np.asarray(system.mobile), final_pairs=np.asarray(st.neighbors.idx),
        final_bond=np.asarray(st.history.bond), reallocations=runner.reallocations,
        frames=len(frames),
    )
