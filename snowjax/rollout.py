"""The one rollout loop: B members through a protocol, recorded as a record spec says.

:func:`rollout` drives a :class:`snowjax.engine.BatchEngine` batch chunk by chunk. Each member
follows the :class:`Protocol` on its own clock: chunks of ``record_interval`` until its kinetic
energy is steady (:func:`steady_state`, from ``t_min`` on, giving up at ``t_max``), or for a
fixed time, then ``record_duration`` of snapshots. What is kept is data, a :class:`Record`
(like diffrax's ``SaveAt``). With ``refill`` the batch slots are a work queue: a member that is
done leaves its slot to the next. Every member ends as one :class:`RunResult`. ``snowjax run``
is a batch of one; ``sweep``, ``reproduce`` and ``fit`` use the same loop.

Example::

    engine = engine_for(spec)
    member = Member(spec, make_params(spec, engine.total_mass)[0].astype(engine.dtype))
    (result,) = rollout(engine, [member], Protocol.of(spec))
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import signal
import threading
import time as _time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .engine import BatchEngine, WarmStart, make_params, observe, stack, take
from .params import Params
from .recording import ProfileSet, TimeProfiles, coarse_grain_frames
from .spec import RunSpec
from .state import ErrorCode, State, describe_error
from .steady import SteadyState, steady_state

__all__ = ["Protocol", "Record", "Member", "RunResult", "Progress", "ChunkEvent", "rollout",
           "Runner", "SimulationError", "Observation", "observe", "steady_state", "SteadyState",
           "terminate_as_interrupt", "in_threads"]


class SimulationError(RuntimeError):
    """A run failed; ``step`` and ``time`` locate the first failing step."""

    def __init__(self, message: str, step: int, time: float, code: int):
        super().__init__(f"{message} at step {step} (t = {time:.6g} s): {describe_error(code)}")
        self.step, self.time, self.code = step, time, code


class Observation(NamedTuple):
    time: float  # s
    kinetic_energy: float  # J per m of depth
    mean_velocity: float  # m s-1, mass-weighted mean of v_x over flowing disks
    max_velocity: float  # m s-1
    bonds: float  # number (sum of bond states) of bonds
    contacts: int  # touching pairs


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How every member runs: a transient, then a recording.

    Args:
      record_interval: chunk length and snapshot interval [s].
      record_duration: length of the recording [s] (at least ``min_frames`` snapshots).
      t_min, t_max: the steady-state test runs from t_min on; the transient ends at t_max [s]
        (counted from the member's start).
      steady_window, steady_tolerance: the plateau test (:func:`steady_state`).
      fixed: True: the transient is exactly ``t_max`` (no test; status "complete").
      min_frames: the fewest snapshots recorded (0, with ``record_duration`` 0 and ``fixed``:
        none; the member ends with its transient).

    Example::

        Protocol.of(spec)                                   # the paper's procedure
        Protocol(record_interval=0.1, record_duration=0.5, t_max=2.0, fixed=True)
    """

    record_interval: float = 0.1
    record_duration: float = 10.0
    t_min: float = 10.0
    t_max: float = 150.0
    steady_window: float = 10.0
    steady_tolerance: float = 0.03
    fixed: bool = False
    min_frames: int = 1

    @classmethod
    def of(cls, spec: RunSpec) -> Protocol:
        """The protocol of a :class:`snowjax.spec.RunSpec`."""
        return cls(spec.record_interval, spec.record_duration, spec.t_min, spec.t_max,
                   spec.steady_window, spec.steady_tolerance)

    def chunk_steps(self, dt: float) -> int:
        return max(1, int(round(self.record_interval / dt)))

    @property
    def n_frames(self) -> int:
        return max(int(self.min_frames), int(round(self.record_duration / self.record_interval)))

    @property
    def transient_chunks(self) -> int:
        return int(round(self.t_max / self.record_interval))


@dataclasses.dataclass(frozen=True)
class Record:
    """What a rollout keeps of each member (besides the per-chunk observables).

    Args:
      profiles: coarse-grain the recording's snapshots (:func:`coarse_grain_frames`).
      state: keep the final State on the host (``RunResult.state``, ``final_state``).
      time_profiles: > 0: also profiles through time, one per this many chunks, over the whole
        run (:class:`snowjax.recording.TimeProfiles`).
    """

    profiles: bool = True
    state: bool = True
    time_profiles: int = 0


@dataclasses.dataclass
class Progress:
    """A member's bookkeeping in its slot (host arrays): what a checkpoint holds."""

    state: Any = None  # State (host) at the last chunk
    t0: float = 0.0  # s, the member's clock when it joined
    times: list = dataclasses.field(default_factory=list)
    series: list = dataclasses.field(default_factory=list)  # [5] observables per chunk
    frames: list = dataclasses.field(default_factory=list)  # recording snapshots
    steady: Any = None  # SteadyState once the transient ended
    recording: bool = False
    chunks: int = 0  # transient chunks run
    wall: float = 0.0  # s, the member's share of the batch's wall time
    time_profiles: Any = None
    reallocations: int = 0

    def to_host(self) -> Progress:
        host = jax.tree_util.tree_map(np.asarray, (self.state, self.frames))
        return dataclasses.replace(self, state=host[0], frames=host[1], times=list(self.times),
                                   series=list(self.series))


class Member(NamedTuple):
    """One member of a rollout.

    Args:
      spec: its run specification (the result's ``spec``).
      params: its Params, or a schedule (anything with ``.at(time)``), unbatched.
      start: a State, a function () -> State called when it takes a slot, or None (the
        engine's start for ``spec.start``).
      reset_clock: start its clock (time, step) at zero.
      progress: a :class:`Progress` from a checkpoint to resume from.
    """

    spec: RunSpec
    params: Any
    start: Any = None
    reset_clock: bool = False
    progress: Progress | None = None


class ChunkEvent:
    """What ``on_chunk`` receives after every chunk of every live member."""

    def __init__(self, phase, observation, states, slot, params, engine, member: int):
        self.phase, self.observation, self.member = phase, observation, member
        self._states, self._slot, self._params, self._engine = states, slot, params, engine
        self.system, self.config, self.rule = engine.system, engine.config, engine.rule

    @property
    def state(self):
        return jax.tree_util.tree_map(lambda x: x[self._slot], self._states)

    @property
    def params(self) -> Params:
        p = jax.tree_util.tree_map(lambda x: x[self._slot], self._params)
        return p.at(self.observation.time)


@dataclasses.dataclass
class RunResult:
    """One member's result: its series, profiles, status and final state.

    ``status`` is "complete", "not-steady", "interrupted" or "failed at t = ... s: ...".
    """

    spec: RunSpec
    sigma_ref: float  # Pa
    params: Params
    times: np.ndarray  # s, after every chunk
    kinetic_energy: np.ndarray  # J m-1
    mean_velocity: np.ndarray  # m s-1
    max_velocity: np.ndarray  # m s-1
    bonds: np.ndarray
    contacts: np.ndarray
    profiles: ProfileSet | None
    status: str
    steady_time: float  # s
    steady_drift: float
    wall_time: float  # s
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
    error_code: int = 0
    state: Any = None  # the final State (host), to continue on the same engine
    batch_size: int = 1
    time_profiles: TimeProfiles | None = None


def member_status(code: int, steady: bool, time: float | None = None) -> str:
    """``complete``, ``not-steady`` or ``failed[ at t = T s]: <what>``."""
    if code:
        at = "" if time is None else f" at t = {time:.4g} s"
        return f"failed{at}: {describe_error(code)}"
    return "complete" if steady else "not-steady"


def rollout(engine: BatchEngine, members: list[Member], protocol: Protocol,
            record: Record = Record(), slots: int | None = None, refill: bool = True,
            progress: Callable | None = None, on_result: Callable | None = None,
            on_chunk: Callable | None = None, shrink_after: float | None = None,
            checkpoint: Callable | None = None, checkpoint_every: float = 300.0
            ) -> list[RunResult | None]:
    """Run ``members`` through ``slots`` batch slots; one :class:`RunResult` per member.

    Args:
      engine: the batched engine of the members' set-up.
      members: the members (:class:`Member`); their params must share one PyTree structure.
      protocol: the transient and recording (:class:`Protocol`).
      record: what to keep (:class:`Record`).
      slots: batch size (default: all members), rounded up to a multiple of the devices.
      refill: a finished member's slot goes to the next member (a work queue); False: members
        run in groups of ``slots``, each group until its slowest member is done.
      progress: ``f(done, total, t_latest)`` after every chunk.
      on_result: ``f(k, result)`` as member ``k`` finishes.
      on_chunk: ``f(ChunkEvent)`` after every chunk of every live member.
      shrink_after: once the queue is empty, shrink the batch to its live members when the wall
        time spent on idle slots reaches this [s] (None: the first chunk's wall time, which
        includes its compilation).
      checkpoint: ``f({k: Progress})`` (host copies) every ``checkpoint_every`` s of wall time
        and on an interrupt.

    A KeyboardInterrupt (or SIGTERM under :func:`terminate_as_interrupt`) ends every live
    member with status "interrupted" and returns; members not started stay None. In a worker
    thread of :func:`in_threads` the signal is seen between two chunks.
    """
    if not members:
        return []
    main = threading.current_thread() is threading.main_thread()
    cfg = engine.config
    n_members = len(members)
    ndev = len(engine.devices)
    slots = max(1, min(int(slots or n_members), n_members))
    if ndev > 1:
        slots = int(math.ceil(slots / ndev) * ndev)
    chunk = protocol.chunk_steps(cfg.dt)
    n_frames = protocol.n_frames
    queue = list(range(n_members))
    results: list = [None] * n_members
    book: dict[int, Progress] = {}
    slot_member: list = [None] * slots
    starts: dict = {}

    def start_of(k):
        mem = members[k]
        if mem.progress is not None and mem.progress.state is not None:
            return jax.tree_util.tree_map(jnp.asarray, mem.progress.state)
        s = mem.start() if callable(mem.start) else mem.start
        if s is None:
            if mem.spec.start not in starts:
                starts[mem.spec.start] = engine.start_state(mem.spec.start)
            s = starts[mem.spec.start]
        if mem.reset_clock:
            s = s._replace(time=jnp.zeros_like(s.time), step=jnp.zeros_like(s.step))
        return s

    def new_book(k, state):
        mem = members[k]
        if mem.progress is not None:  # a copy: the caller's Progress stays as it was
            return copy.deepcopy(dataclasses.replace(mem.progress, state=None))
        b = Progress(t0=float(state.time))
        if record.time_profiles:
            b.time_profiles = TimeProfiles(record.time_profiles, cfg)
        b.recording = protocol.fixed and protocol.transient_chunks <= 0
        return b

    def params_of(k):
        return members[k].params.astype(engine.dtype)

    def fill(ks):
        """A fresh batch of members ``ks`` (padded with a stale copy of the last one)."""
        nonlocal states, params
        init = [start_of(k) for k in ks]
        states = engine.adopt(init + [init[-1]] * (slots - len(ks)))
        params = stack([params_of(k) for k in ks] + [params_of(ks[-1])] * (slots - len(ks)))
        for m, k in enumerate(ks):
            book[k] = new_book(k, init[m])
            slot_member[m] = k

    def join(m, k):
        nonlocal states, params
        new = engine.conform(start_of(k), states, m)
        states = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x), states, new)
        params = jax.tree_util.tree_map(lambda b, x: b.at[m].set(x), params, params_of(k))
        book[k] = new_book(k, new)
        slot_member[m] = k

    def park(m, err):
        """Slot ``m`` of a failed member, left empty: a copy of a clean live member, so that
        the next chunks run unguarded (:meth:`BatchEngine.run_chunk`)."""
        nonlocal states, params
        src = [s for s, k in enumerate(slot_member) if k is not None and not err[s]]
        if src:  # its state and its parameters: the failed member's would fail again
            states, params = (jax.tree_util.tree_map(lambda x: x.at[m].set(x[src[0]]), t)
                              for t in (states, params))

    def finish(m, k, code, status=None):
        b = book.pop(k)
        mem = members[k]
        st = b.steady
        host = take(states, m)
        if status is None:
            steady = protocol.fixed or (st is not None and st.steady)
            status = member_status(int(code), steady, float(host.time) + cfg.dt)
        prof = None
        if b.frames and not code and record.profiles:
            prof = coarse_grain_frames(b.frames, cfg)
        series = np.asarray(b.series, float).reshape(-1, 5)
        b.times = b.times[:series.shape[0]]  # an interrupt between the two appends
        system = engine.system
        col = engine.column
        p, sigma_ref = make_params(mem.spec, engine.total_mass) if col is not None else (
            mem.params, float("nan"))
        res = RunResult(
            spec=mem.spec, sigma_ref=sigma_ref, params=p, times=np.asarray(b.times, float),
            kinetic_energy=series[:, 0], mean_velocity=series[:, 1], max_velocity=series[:, 2],
            bonds=series[:, 3], contacts=series[:, 4], profiles=prof, status=status,
            steady_time=float(st.time) if st is not None else float("nan"),
            steady_drift=float(st.relative_drift) if st is not None else float("nan"),
            wall_time=b.wall, steps=int(host.step),
            n_mobile=int(np.sum(np.asarray(system.mobile))),
            packing_volume_fraction=(col.packing_volume_fraction if col is not None
                                     else float("nan")),
            final_position=host.position, final_radius=np.asarray(system.radius),
            final_mobile=np.asarray(system.mobile), final_pairs=np.asarray(host.pairs),
            final_bond=np.asarray(host.pair_history.bond),
            reallocations=engine.reallocations + b.reallocations, frames=len(b.frames),
            final_state=WarmStart.of(host, system.radius) if record.state else None,
            error_code=int(code), state=host if record.state else None, batch_size=slots,
            time_profiles=b.time_profiles)
        results[k] = res
        if on_result is not None:
            on_result(k, res)

    def snapshot_progress():
        out, host = {}, jax.tree_util.tree_map(np.asarray, states)  # one transfer
        for m, k in enumerate(slot_member):
            if k is not None:
                b = dataclasses.replace(book[k], state=take(host, m),
                                        reallocations=book[k].reallocations
                                        + engine.reallocations)
                out[k] = b.to_host()
        return out

    states = params = None
    fill([queue.pop(0) for _ in range(min(slots, len(queue)))])
    idle_wall, compile_wall = 0.0, shrink_after
    last_checkpoint = _time.perf_counter()
    consistent = True  # the bookkeeping matches ``states`` (false while it is updated)
    try:
        while any(k is not None for k in slot_member):
            consistent = True
            if main:
                _Signals.critical = False
            if _Signals.pending is not None:  # a worker leaves it for in_threads' other threads
                if main:
                    _Signals.pending = None
                raise KeyboardInterrupt("signal")
            busy = sum(k is not None for k in slot_member)
            t_chunk = _time.perf_counter()
            states, obs = engine.run_chunk(states, params, chunk)
            consistent = False
            if main:
                _Signals.critical = True
            err, t_all = np.asarray(states.error), np.asarray(states.time, float)
            t_chunk = _time.perf_counter() - t_chunk
            if compile_wall is None:
                compile_wall = t_chunk
            if refill and not queue:
                idle_wall += t_chunk * (slots - busy) / slots
            want = record.time_profiles or any(
                k is not None and book[k].recording and not err[m]
                for m, k in enumerate(slot_member))
            snaps = engine.snapshots(states, params) if want else None
            if snaps is not None:  # one transfer; the members' frames are host slices of it
                snaps = jax.tree_util.tree_map(np.asarray, snaps)
            for m, k in enumerate(slot_member):
                if k is None:
                    continue
                b = book[k]
                t = float(t_all[m])
                b.times.append(t)
                b.series.append(obs[m])
                b.wall += t_chunk / slots
                frame = (jax.tree_util.tree_map(lambda x, m=m: x[m].copy(), snaps)
                         if snaps is not None else None)
                if b.time_profiles is not None and not err[m]:
                    b.time_profiles.add(frame, t)
                if on_chunk is not None:
                    o = Observation(t, *(float(x) for x in obs[m][:4]), int(obs[m][4]))
                    on_chunk(ChunkEvent("recording" if b.recording else "transient", o,
                                        states, m, params, engine, k))
                done = bool(err[m])
                if done:
                    pass
                elif b.recording:
                    b.frames.append(frame)
                    done = len(b.frames) >= n_frames
                else:
                    b.chunks += 1
                    elapsed = t - b.t0
                    if protocol.fixed:
                        b.recording = b.chunks >= protocol.transient_chunks
                        done = b.recording and n_frames == 0  # a transient only
                    elif elapsed + 1e-9 >= protocol.t_min:
                        st = steady_state(b.times, np.asarray(b.series)[:, 0],
                                          window=protocol.steady_window,
                                          tolerance=protocol.steady_tolerance)
                        b.steady = st
                        b.recording = st.steady or elapsed >= protocol.t_max - 1e-9
                if done:
                    finish(m, k, err[m])
                    slot_member[m] = None
                    if refill and queue:
                        join(m, queue.pop(0))
                    elif err[m]:
                        park(m, err)
            if not refill and queue and all(k is None for k in slot_member):
                fill([queue.pop(0) for _ in range(min(slots, len(queue)))])
            if progress is not None:
                live_t = [t_all[m] for m, k in enumerate(slot_member) if k is not None]
                progress(sum(r is not None for r in results), n_members,
                         float(max(live_t) if live_t else t_all.max()))
            live = [m for m, k in enumerate(slot_member) if k is not None]
            size = len(live) if len(live) < ndev else int(math.ceil(len(live) / ndev) * ndev)
            if refill and not queue and live and size < slots and idle_wall >= compile_wall:
                keep = np.asarray(live + [live[-1]] * (size - len(live)))
                states = jax.tree_util.tree_map(lambda x, keep=keep: x[keep], states)
                params = jax.tree_util.tree_map(lambda x, keep=keep: x[keep], params)
                slot_member = [slot_member[m] for m in live] + [None] * (size - len(live))
                slots, idle_wall = size, 0.0
            if checkpoint is not None and live and (
                    _time.perf_counter() - last_checkpoint >= checkpoint_every):
                checkpoint(snapshot_progress())
                last_checkpoint = _time.perf_counter()
    except KeyboardInterrupt:
        if main:
            _Signals.critical = True
        if checkpoint is not None and consistent:
            checkpoint(snapshot_progress())
        for m, k in enumerate(slot_member):
            if k is not None:
                finish(m, k, 0, status="interrupted")
    finally:
        if main:
            _Signals.critical = False
    return results


class _Signals:
    """Interrupts that arrive while a rollout updates its bookkeeping, or while rollouts run in
    :func:`in_threads`' workers, wait for the next chunk."""

    critical = False
    workers = 0  # in_threads calls running
    pending: int | None = None


def _on_signal(signum, frame):  # noqa: ARG001
    if _Signals.critical or _Signals.workers:
        _Signals.pending = signum
        return
    raise KeyboardInterrupt(f"signal {signum}")


def in_threads(fn: Callable, lanes: list[list[tuple]]) -> list[list]:
    """``[[fn(*job) for job in lane] for lane in lanes]``, each lane in its own thread (e.g.
    one per device; ``fn`` places its own work there), its jobs in turn. A KeyboardInterrupt
    (Ctrl-C, or SIGTERM under :func:`terminate_as_interrupt`) stops every lane at its running
    rollout's next chunk, or before its next job, and is raised here once all threads have
    ended. A job's exception ends its lane and is raised after the other lanes end.

    Example::

        in_threads(lambda d, k: run_on(d, k), [[(d, 0), (d, 2)], [(e, 1), (e, 3)]])
    """
    def lane(jobs):
        out = []
        for job in jobs:
            if _Signals.pending is not None:
                raise KeyboardInterrupt("signal")
            out.append(fn(*job))
        return out

    if len(lanes) <= 1:
        return [[fn(*job) for job in jobs] for jobs in lanes]
    from concurrent.futures import ThreadPoolExecutor, wait

    futures = []
    try:
        _Signals.workers += 1
        with ThreadPoolExecutor(len(lanes)) as pool:
            while True:
                try:
                    while len(futures) < len(lanes) and _Signals.pending is None:
                        futures.append(pool.submit(lane, lanes[len(futures)]))
                    wait(futures)
                    break
                except KeyboardInterrupt:  # no handler installed: tell the workers
                    _Signals.pending = signal.SIGINT
        interrupted = _Signals.pending is not None or len(futures) < len(lanes)
    finally:
        _Signals.workers = max(0, _Signals.workers - 1)  # an interrupt may precede the += 1
        if not _Signals.workers:
            _Signals.pending = None
    if interrupted:
        raise KeyboardInterrupt("signal")
    return [f.result() for f in futures]


@contextlib.contextmanager
def terminate_as_interrupt():
    """Within the block, SIGTERM (a batch scheduler's wall-time limit) and Ctrl-C end a
    rollout as "interrupted", between two chunks, so that what was done is written."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        _Signals.pending = None


class Runner:
    """One simulation on a :class:`snowjax.step.Simulator`, chunk by chunk (a batch of one).

    Args:
      sim: the simulator; schedule: Params or a schedule; state: the start State;
      chunk_steps: steps per chunk; max_reallocations: table reallocations allowed.

    Example::

        runner = Runner(sim, params, state, chunk_steps=1000)
        obs = runner.run_chunk()  # reallocates on overflow, raises SimulationError on NaN
    """

    def __init__(self, sim, schedule, state: State, chunk_steps: int = 1000,
                 max_reallocations: int = 8):
        if chunk_steps <= 0:
            raise ValueError(f"chunk_steps must be positive, got {chunk_steps}")
        self.engine = BatchEngine(None, sim=sim, devices=jax.devices()[:1])
        self.schedule = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], schedule)
        self.state = state
        self.chunk_steps = int(chunk_steps)
        self.max_reallocations = max_reallocations

    @property
    def time(self) -> float:
        return float(self.state.time)

    @property
    def step(self) -> int:
        return int(self.state.step)

    @property
    def reallocations(self) -> int:
        return self.engine.reallocations

    def run_chunk(self, n_steps: int | None = None) -> Observation:
        n = self.chunk_steps if n_steps is None else int(n_steps)
        good = self.state._replace(error=jnp.zeros((), jnp.int32))
        batched = stack([good])
        new, obs = self.engine.run_chunk(batched, self.schedule, n, self.max_reallocations)
        new = jax.tree_util.tree_map(lambda x: x[0], new)
        code = int(new.error)
        if code:
            step = int(new.step) + 1
            msg = ("neighbour list kept overflowing after "
                   f"{self.engine.reallocations} reallocations"
                   if code & ErrorCode.NEIGHBOR_OVERFLOW else "simulation failed")
            raise SimulationError(msg, step, step * self.engine.config.dt, code)
        self.state = new
        ke, vmean, vmax, bonds, contacts = (float(x) for x in obs[0])
        return Observation(self.time, ke, vmean, vmax, bonds, int(contacts))
