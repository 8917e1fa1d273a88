"""One time step, as a pure function of (state, parameters): ``init_fn, step_fn = simulator(...)``.

Integration is PFC's central-difference (leapfrog) scheme: velocities live at half steps,

    v(t + dt/2) = v(t - dt/2) + dt F(t) / m,   x(t + dt) = x(t) + dt v(t + dt/2),

and likewise for rotation with I = m r^2 / 2. Ground disks never move. Forces at t use positions
at t and velocities at t - dt/2 (dashpots and incremental springs), as in PFC.

Each step first checks the neighbour criterion (:mod:`snowjax.neighbors`) and rebuilds the list
with ``lax.cond`` when needed, carrying the contact history over. Failures are flags in
``State.error`` that the host checks between compiled chunks (see :mod:`snowjax.rollout`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .forces import pair_interactions
from .neighbors import NeighborBuilder, displacement_criterion, neighbor_builder, remap_history
from .params import Config
from .space import strip
from .state import ContactHistory, ErrorCode, State, System

__all__ = ["Simulator", "simulator", "kinetic_energy", "needs_rebuild"]


class Simulator(NamedTuple):
    init_fn: callable
    step_fn: callable
    rebuild_fn: callable
    builder: NeighborBuilder
    system: System
    config: Config


def kinetic_energy(state: State, system: System):
    """Translational + rotational kinetic energy of the flowing disks [J per m of depth]."""
    v2 = jnp.sum(state.velocity**2, axis=-1)
    ke = 0.5 * system.mass * v2 + 0.5 * system.inertia * state.angular_velocity**2
    return jnp.sum(jnp.where(system.mobile, ke, 0.0))


def needs_rebuild(state: State, sim: Simulator):
    """[] bool: the neighbour criterion asks for a rebuild before the next step (as ``step_fn``)."""
    cfg = sim.config
    crit = displacement_criterion(jax.lax.stop_gradient(state.displacement), state.band,
                                  sim.system.mobile, sim.builder.n_bands)
    return crit >= (1.0 - cfg.rebuild_safety) * cfg.skin


def simulator(system: System, config: Config, rule, auto_rebuild: bool = True) -> Simulator:
    """Build the pure functions of a simulation.

    ``init_fn(position, velocity, omega=None, bonded=False, extra_capacity=0) -> State`` runs on
    the host (it allocates the neighbour list). ``step_fn(state, params) -> State`` is pure and
    jit-able; ``params`` is a :class:`snowjax.params.Params` or a schedule (anything with
    ``.at(time) -> Params``). ``rebuild_fn(state) -> State`` forces a neighbour rebuild.

    ``auto_rebuild=False`` leaves the rebuild to the caller: ``step_fn`` still records the
    criterion and flags a stale list, but never rebuilds. Batched drivers need this: under
    ``vmap`` the per-member ``lax.cond`` becomes a select that rebuilds every member every step,
    so :mod:`snowjax.sweep` decides once per step for the whole batch, outside ``vmap``, with
    :func:`needs_rebuild`.
    """
    n = int(system.radius.shape[0])
    n_mobile = int(jnp.sum(system.mobile))
    builder = neighbor_builder(config, n, n_mobile)
    space = strip(config.length)
    dtype = jnp.dtype(config.dtype)
    dt = config.dt
    trigger = (1.0 - config.rebuild_safety) * config.skin
    mobile = system.mobile

    def rebuild(state: State, touching_old=None) -> State:
        nbrs = builder.rebuild(jax.lax.stop_gradient(state.position), state.neighbors)
        history, err = remap_history(state.neighbors.idx, state.history, nbrs.idx, n, touching_old)
        err = err | jnp.where(nbrs.did_buffer_overflow, ErrorCode.NEIGHBOR_OVERFLOW, 0)
        return state._replace(
            neighbors=nbrs,
            history=history,
            displacement=jnp.zeros_like(state.displacement),
            band=builder.bands(state.position),
            error=state.error | err.astype(jnp.int32),
            rebuilds=state.rebuilds + 1,
        )

    def init_fn(position, velocity, omega=None, extra_capacity: int = 0, history=None,
                neighbors=None):
        position = jnp.asarray(position, dtype)
        velocity = jnp.asarray(velocity, dtype)
        omega = jnp.zeros((n,), dtype) if omega is None else jnp.asarray(omega, dtype)
        nbrs = builder.allocate(position, extra_capacity) if neighbors is None else neighbors
        capacity = nbrs.idx.shape[1]
        if history is None:
            history = ContactHistory.zeros(capacity, dtype)
        err = jnp.where(nbrs.did_buffer_overflow, ErrorCode.NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
        return State(
            position=position,
            velocity=velocity,
            angular_velocity=omega,
            history=history,
            neighbors=nbrs,
            displacement=jnp.zeros_like(position),
            band=builder.bands(position),
            time=jnp.zeros((), dtype),
            step=jnp.zeros((), jnp.int32),
            error=err,
            criterion=jnp.zeros((), dtype),
            rebuilds=jnp.zeros((), jnp.int32),
        )

    def step_fn(state: State, schedule) -> State:
        params = schedule.at(state.time)
        # the criterion and the list only decide which pairs are looked at: not differentiated
        # (the sqrt in the criterion has an infinite derivative at zero displacement)
        crit = displacement_criterion(jax.lax.stop_gradient(state.displacement), state.band,
                                      mobile, builder.n_bands)
        stale = jnp.where(crit >= config.skin, ErrorCode.STALE_NEIGHBORS, 0).astype(jnp.int32)
        state = state._replace(error=state.error | stale,
                               criterion=jnp.maximum(state.criterion, crit))
        if auto_rebuild:
            state = jax.lax.cond(crit >= trigger, rebuild, lambda s: s, state)

        pairs = state.neighbors.idx
        res = pair_interactions(state.position, state.velocity, state.angular_velocity,
                                state.history, pairs, system, params, config, rule,
                                space.displacement)
        # one scatter-add of (F_x, F_y, torque) for both ends of every pair slot
        idx = jnp.concatenate([pairs[0], pairs[1]])
        ft = jnp.concatenate([
            jnp.concatenate([res.force, res.torque_i[:, None]], axis=1),
            jnp.concatenate([-res.force, res.torque_j[:, None]], axis=1)])
        acc3 = jnp.zeros((n + 1, 3), dtype).at[idx].add(ft)[:n]
        force, torque = acc3[:, :2], acc3[:, 2]

        g = jnp.stack([params.gravity * jnp.sin(params.slope),
                       -params.gravity * jnp.cos(params.slope)]).astype(dtype)
        acc = force / system.mass[:, None] + g[None, :]
        alpha = torque / system.inertia
        velocity = jnp.where(mobile[:, None], state.velocity + dt * acc, 0.0)
        omega = jnp.where(mobile, state.angular_velocity + dt * alpha, 0.0)
        dx = dt * velocity
        position = space.shift(state.position, dx)

        bad = ~(jnp.all(jnp.isfinite(position)) & jnp.all(jnp.isfinite(velocity)))
        runaway = jnp.max(res.overlap_ratio) > config.max_overlap_ratio
        # a flowing disk below the ground-disk centres has gone through the ground row
        runaway = runaway | jnp.any(mobile & (position[:, 1] < 0.0))
        err = (jnp.where(bad, ErrorCode.NAN, 0) | jnp.where(runaway, ErrorCode.OVERLAP, 0))
        return state._replace(
            position=position,
            velocity=velocity,
            angular_velocity=omega,
            history=res.history,
            displacement=state.displacement + dx,
            time=(state.step + 1).astype(dtype) * jnp.asarray(dt, dtype),
            step=state.step + 1,
            error=state.error | err.astype(jnp.int32),
        )

    return Simulator(init_fn, step_fn, rebuild, builder, system, config)
