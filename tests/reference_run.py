"""The procedure of ``snowjax run`` written plainly, as the reference of the batched loop.

One unbatched simulator that rebuilds its own contact table inside the step (``lax.cond``),
chunks of ``record_interval``, the steady-state test after each chunk from ``t_min`` on, then
``record_duration`` of snapshots coarse-grained. No vmap, no work queue, no per-member select.
"""

import jax
import jax.numpy as jnp
import numpy as np

from snowjax.engine import make_params, observe, snapshot
from snowjax.recording import coarse_grain_frames
from snowjax.rollout import steady_state
from snowjax.rules import make_rule
from snowjax.setup import bond_all_contacts, build_column, initial_velocity
from snowjax.step import simulator


def reference_run(spec):
    """(times [n], series [n, 5], ProfileSet, final State, status) of ``spec``."""
    cfg = spec.config
    column = build_column(cfg, spec.seed)
    system = column.system
    sim = simulator(system, cfg, make_rule(spec.rule, spec.width))  # in-step rebuilds
    mass = float(jnp.sum(jnp.where(system.mobile, system.mass, 0.0)))
    params = make_params(spec, mass)[0].astype(jnp.dtype(cfg.dtype))
    vel = initial_velocity(column.position, np.asarray(system.mobile), spec.start, cfg)
    state = sim.init_fn(column.position, vel)
    if spec.start.bonded:
        state = bond_all_contacts(state, system, cfg.length)
    n = max(1, int(round(spec.record_interval / cfg.dt)))

    @jax.jit
    def chunk(s):
        s = jax.lax.scan(lambda s, _: (sim.step_fn(s, params), None), s, None, length=n)[0]
        return s, jnp.stack([jnp.asarray(x, s.position.dtype) for x in observe(s, system)])

    snap = jax.jit(lambda s: snapshot(s, system, params, cfg, sim.rule))
    times, series, steady = [], [], None
    while state.time < spec.t_max - 1e-9:
        state, obs = chunk(state)
        assert int(state.error) == 0
        times.append(float(state.time))
        series.append(np.asarray(obs, float))
        if times[-1] + 1e-9 >= spec.t_min:
            steady = steady_state(times, np.asarray(series)[:, 0], window=spec.steady_window,
                                  tolerance=spec.steady_tolerance)
            if steady.steady:
                break
    frames = []
    for _ in range(max(1, int(round(spec.record_duration / spec.record_interval)))):
        state, obs = chunk(state)
        times.append(float(state.time))
        series.append(np.asarray(obs, float))
        frames.append(snap(state))
    status = "complete" if steady is not None and steady.steady else "not-steady"
    return np.array(times), np.array(series), coarse_grain_frames(frames, cfg), state, status
