"""Rollouts: compiled chunks of steps, failure handling, steady-state detection, recording.

A chunk is ``lax.scan`` over ``n`` steps, compiled once per (simulator, n). Between chunks the
host looks at ``State.error`` (jax-md style: failures are flags, checked outside ``jit``):

* neighbour/cell-list overflow: reallocate a larger list from the last good state (the state at
  the start of the chunk), carry the contact history over, and redo the chunk;
* NaN, runaway overlap, a stale list or a lost bond: raise :class:`SimulationError` with the
  first failing step and its simulated time (found from the per-step error record).

Usage::

    runner = Runner(sim, params, state, chunk_steps=1000)
    while runner.time < 5.0:
        obs = runner.run_chunk()       # reallocates on overflow, raises on NaN
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .state import ErrorCode, State, describe_error
from .step import Simulator, kinetic_energy
from .table import remap_table_history

__all__ = ["SimulationError", "Runner", "Observation", "observe", "steady_state", "SteadyState"]


class SimulationError(RuntimeError):
    """A run failed; ``step`` and ``time`` locate the first failing step."""

    def __init__(self, message: str, step: int, time: float, code: int):
        super().__init__(f"{message} at step {step} (t = {time:.6g} s): {describe_error(code)}")
        self.step, self.time, self.code = step, time, code


class Observation(NamedTuple):
    time: float
    kinetic_energy: float  # J per m of depth
    mean_velocity: float  # m s-1, mass-weighted mean of v_x over flowing disks
    max_velocity: float  # m s-1
    bonds: float  # number (sum of bond states) of bonds
    contacts: int  # touching pairs


def observe(state: State, system) -> tuple:
    """(kinetic energy, mean v_x, max v_x, bond count, contact count) of one State (jit-able).

    Bonds and contacts count each pair once (the upper view of the contact table).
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


def make_chunk(sim: Simulator, n_steps: int):
    """Compiled ``(state, schedule) -> (state, per-step error [n], observables)``."""

    def chunk(state, schedule):
        def body(s, _):
            s = sim.step_fn(s, schedule)
            return s, s.error

        state, errors = jax.lax.scan(body, state, None, length=n_steps)
        return state, errors, observe(state, sim.system)

    return jax.jit(chunk)


class Runner:
    """Host driver of one simulation: chunks, error handling, reallocation."""

    def __init__(self, sim: Simulator, schedule, state: State, chunk_steps: int = 1000,
                 max_reallocations: int = 8):
        if chunk_steps <= 0:
            raise ValueError(f"chunk_steps must be positive, got {chunk_steps}")
        self.sim, self.schedule, self.state = sim, schedule, state
        self.chunk_steps = int(chunk_steps)
        self.max_reallocations = max_reallocations
        self.extra_capacity = 0
        self.reallocations = 0
        self._chunks: dict[int, object] = {}

    @property
    def time(self) -> float:
        return float(self.state.time)

    @property
    def step(self) -> int:
        return int(self.state.step)

    def _chunk_fn(self, n: int):
        if n not in self._chunks:
            self._chunks[n] = make_chunk(self.sim, n)
        return self._chunks[n]

    def reallocate(self, state: State) -> State:
        """A larger neighbour list for ``state`` (host), with its history carried over."""
        self.extra_capacity += 1
        self.reallocations += 1
        builder = self.sim.builder
        nbrs = builder.allocate(state.position, extra_capacity=self.extra_capacity)
        history, _ = remap_table_history(state.neighbors, state.history, nbrs)
        return state._replace(
            neighbors=nbrs, history=history, displacement=jnp.zeros_like(state.displacement),
            band=builder.bands(state.position), error=jnp.zeros((), jnp.int32),
            criterion=jnp.zeros_like(state.criterion),
        )

    def run_chunk(self, n_steps: int | None = None) -> Observation:
        n = self.chunk_steps if n_steps is None else int(n_steps)
        good = self.state._replace(error=jnp.zeros((), jnp.int32))
        while True:
            new, errors, obs = self._chunk_fn(n)(good, self.schedule)
            code = int(new.error)
            if code == 0:
                break
            errors = np.asarray(errors)
            first = int(np.argmax(errors != 0))
            first_code = int(errors[first])
            if first_code == ErrorCode.NEIGHBOR_OVERFLOW or (
                first_code & ErrorCode.NEIGHBOR_OVERFLOW
            ):
                if self.reallocations >= self.max_reallocations:
                    raise SimulationError("neighbour list kept overflowing after "
                                          f"{self.reallocations} reallocations",
                                          int(good.step) + first + 1,
                                          float(good.time) + (first + 1) * self.sim.config.dt,
                                          first_code)
                good = self.reallocate(good)
                continue
            raise SimulationError("simulation failed", int(good.step) + first + 1,
                                  float(good.time) + (first + 1) * self.sim.config.dt, first_code)
        self.state = new
        ke, vmean, vmax, bonds, contacts = (float(x) for x in obs)
        return Observation(self.time, ke, vmean, vmax, bonds, int(contacts))


@dataclasses.dataclass
class SteadyState:
    """Result of the plateau test on a kinetic-energy series."""

    steady: bool
    time: float  # s, when the plateau was declared (nan if not)
    relative_drift: float  # |slope| * horizon / mean over the last window
    window: float  # s


def steady_state(times, energy, window: float = 10.0, horizon: float = 10.0,
                 tolerance: float = 0.03, floor: float = 1e-3,
                 min_time: float = 0.0) -> SteadyState:
    """Kinetic-energy plateau test (the paper: "the kinetic energy reaches a steady value").

    Two conditions over the last two windows of ``window`` seconds each:

    1. a least-squares line through KE(t) over the last window drifts by less than
       ``tolerance`` times the window mean over ``horizon`` seconds (the recording length);
    2. the means of the last two windows differ by less than ``tolerance`` of their mean.

    (1) accepts a slow exponential approach with time constant tau once
    (horizon / tau) (KE - KE_inf) / KE < tolerance; (2) rejects a flow that paused on a
    shoulder before decaying further (seen with the bonded plug of scenario 7). A series whose
    last-window mean is below ``floor`` J/m (a stopped flow) is steady. Noise of a few per cent
    averages out in the fit and the means.
    """
    t = np.asarray(times, dtype=float)
    e = np.asarray(energy, dtype=float)
    if t.size < 3 or t[-1] - t[0] < 2 * window or t[-1] < min_time:
        return SteadyState(False, float("nan"), float("nan"), window)
    sel = t >= t[-1] - window
    prev = (t >= t[-1] - 2 * window) & ~sel
    tt, ee = t[sel], e[sel]
    if tt.size < 3:  # a window of fewer than 3 samples (window <= 2 sampling intervals)
        return SteadyState(False, float("nan"), float("nan"), window)
    mean = float(np.mean(ee))
    if mean < floor:
        return SteadyState(True, float(t[-1]), 0.0, window)
    slope = float(np.polyfit(tt - tt.mean(), ee, 1)[0])
    drift = max(abs(slope) * horizon / mean,
                abs(mean - float(np.mean(e[prev]))) / mean if prev.any() else np.inf)
    ok = drift < tolerance
    return SteadyState(ok, float(t[-1]) if ok else float("nan"), drift, window)
