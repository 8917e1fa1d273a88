"""One time step, as a pure function of (state, parameters): ``init_fn, step_fn = simulator(...)``.

Leapfrog (PFC's central difference): velocities live at half steps, and forces at t use the
positions at t and the velocities at t - dt/2; ground disks never move (docs/MODEL.md §7).
Forces come from the contact table (:mod:`snowjax.table`), one evaluation per pair. Each step
checks the neighbour criterion (:mod:`snowjax.neighbors`) and rebuilds the table with
``lax.cond`` when needed, carrying the contact history over. Failures are bits of
``State.error`` that the host checks between compiled chunks (:mod:`snowjax.engine`,
:mod:`snowjax.rollout`). How the table step is laid out: docs/NOTES.md §4.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .barrier import stored
from .forces import PairEnd, pair_law
from .params import Config, ParameterError
from .space import strip
from .state import ContactHistory, ErrorCode, State, System, as_array
from .table import (
    TableBuilder,
    bonded_rows,
    native_rebuild,
    remap_table_history,
    table_builder,
)

__all__ = ["Simulator", "simulator", "kinetic_energy", "needs_rebuild", "step_kernel"]


class Simulator(NamedTuple):
    init_fn: callable
    step_fn: callable
    rebuild_fn: callable
    builder: TableBuilder
    system: System
    config: Config
    rule: object = None


def kinetic_energy(state: State, system: System):
    """Translational + rotational kinetic energy of the flowing disks [J per m of depth]."""
    v2 = jnp.sum(state.velocity**2, axis=-1)
    ke = 0.5 * system.mass * v2 + 0.5 * system.inertia * state.angular_velocity**2
    return jnp.sum(jnp.where(system.mobile, ke, 0.0))


def rebuild_trigger(config: Config) -> float:
    """The criterion [m] at which a step rebuilds the table first: (1 - rebuild_safety) skin."""
    return (1.0 - config.rebuild_safety) * config.skin


def needs_rebuild(state: State, sim: Simulator):
    """[] bool: the neighbour criterion asks for a rebuild before the next step (as ``step_fn``)."""
    return state.criterion >= rebuild_trigger(sim.config)


def simulator(system: System, config: Config, rule, auto_rebuild: bool = True) -> Simulator:
    """Build the pure functions of a simulation (``rule``: a :mod:`snowjax.rules` rule).

    Returns a :class:`Simulator` with
      ``init_fn(position [N, 2] m, velocity [N, 2] m s-1, omega=None, extra_capacity=0,
      history=None, neighbors=None) -> State``, on the host (it allocates the contact table);
      ``step_fn(state, params, token=None) -> State``, pure and jit-able; ``params`` is a
      :class:`snowjax.params.Params` or a schedule (``.at(time) -> Params``); ``token`` (int
      >= 0, default the state's step) drives the pair law's compiler barriers: under ``vmap``
      pass an unbatched one (``in_axes=None``), or the step runs slower;
      ``rebuild_fn(state) -> State``, a forced neighbour rebuild.

    ``State.criterion`` is the criterion of ``State.displacement``: each step computes it for
    the displacement it leaves, and a rebuild zeroes both. ``auto_rebuild=False``: ``step_fn``
    flags a stale table but never rebuilds; batched drivers
    (:class:`snowjax.engine.BatchEngine`) decide outside ``vmap`` with :func:`needs_rebuild`
    (docs/NOTES.md §4).
    """
    if config.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ParameterError(
            "Config.dtype 'float64' needs JAX's 64-bit mode, which is off (JAX would silently "
            "compute in float32): call jax.config.update('jax_enable_x64', True) before making "
            "any JAX array (snowjax run/sweep --dtype float64 do this), or use 'float32'")
    n = int(system.radius.shape[0])
    builder = table_builder(config, np.asarray(system.radius), np.asarray(system.mass),
                            np.asarray(system.mobile))
    n_rows = builder.n_rows
    space = strip(config.length)
    dtype = jnp.dtype(config.dtype)
    dt = config.dt
    trigger = rebuild_trigger(config)

    kernel = step_kernel(config, rule)

    def rebuild(state: State, touching_old=None) -> State:
        if kernel == "native" and touching_old is None:  # the same table, in one native call
            nbrs, history, err = native_rebuild(builder, state.position, state.neighbors,
                                                state.history)
        else:
            nbrs = builder.rebuild(jax.lax.stop_gradient(state.position), state.neighbors,
                                   bonded_rows(state.neighbors, state.history.bond))
            history, err = remap_table_history(state.neighbors, state.history, nbrs,
                                               touching_old)
        err = err | jnp.where(nbrs.did_buffer_overflow, ErrorCode.NEIGHBOR_OVERFLOW, 0)
        return state._replace(
            neighbors=nbrs,
            history=history,
            displacement=jnp.zeros_like(state.displacement),
            criterion=jnp.zeros_like(state.criterion),
            band=builder.bands(state.position),
            error=state.error | err.astype(jnp.int32),
            rebuilds=state.rebuilds + 1,
        )

    def init_fn(position, velocity, omega=None, extra_capacity: int = 0, history=None,
                neighbors=None):
        position = as_array(position, dtype)
        velocity = as_array(velocity, dtype)
        omega = as_array(np.zeros((n,), dtype) if omega is None else omega, dtype)
        nbrs = builder.allocate(position, extra_capacity) if neighbors is None else neighbors
        if history is None:
            history = ContactHistory.zeros(nbrs.nbr.shape, dtype)
        err = jnp.where(nbrs.did_buffer_overflow, ErrorCode.NEIGHBOR_OVERFLOW, 0).astype(jnp.int32)
        return State(
            position=position,
            velocity=velocity,
            angular_velocity=omega,
            history=history,
            neighbors=nbrs,
            displacement=as_array(np.zeros(position.shape, dtype), dtype),
            band=builder.bands(position),
            time=as_array(np.zeros((), dtype), dtype),
            step=as_array(np.zeros((), np.int32), jnp.int32),
            error=err,
            criterion=as_array(np.zeros((), dtype), dtype),
            rebuilds=as_array(np.zeros((), np.int32), jnp.int32),
        )

    context = _Context(system, config, rule, n_rows, space, builder)

    def step_fn(state: State, schedule, token=None) -> State:
        params = schedule.at(state.time)
        crit = state.criterion
        stale = jnp.where(crit >= config.skin, ErrorCode.STALE_NEIGHBORS, 0).astype(jnp.int32)
        state = state._replace(error=state.error | stale)
        if auto_rebuild:
            state = jax.lax.cond(crit >= trigger, rebuild, lambda s: s, state)

        if kernel == "native":
            position, velocity, omega, displacement, history, err, crit = _native_advance(
                state, params, context)
        else:
            position, velocity, omega, displacement, history, err, crit = _advance(
                state, params, context, state.step if token is None else token)
        return state._replace(
            position=position,
            velocity=velocity,
            angular_velocity=omega,
            history=history,
            displacement=displacement,
            criterion=crit,
            time=(state.step + 1).astype(dtype) * jnp.asarray(dt, dtype),
            step=state.step + 1,
            error=state.error | err,
        )

    return Simulator(init_fn, step_fn, rebuild, builder, system, config, rule)


class _Context(NamedTuple):
    system: System
    config: Config
    rule: object
    n_rows: int
    space: object
    builder: TableBuilder  # the rebuild criterion's constants


def step_kernel(config: Config, rule) -> str:
    """The kernel ``Config.step_kernel`` resolves to for ``rule``: "native" or "xla".

    "auto" is "native" where :func:`snowjax.native.available` and the rule is exact or
    smooth, else "xla" (with a RuntimeWarning, once, when the kernel did not build); "native"
    raises :class:`ParameterError` where it cannot run.

    Example::

        step_kernel(Config(step_kernel="auto"), ExactRule())  # "native" where g++ is found
    """
    from . import native
    from .rules import ExactRule, SmoothRule

    if config.step_kernel == "xla":
        return "xla"
    known = isinstance(rule, ExactRule | SmoothRule)
    if known and native.available():
        return "native"
    why = (native.build_error() if known else
           f"the native kernel knows the exact and smooth rules only, not {rule!r}")
    if config.step_kernel == "native":
        raise ParameterError(f"Config.step_kernel 'native' cannot run here: {why}. "
                             "Allowed: 'auto' (native where it can run), 'xla'")
    if known and not _WARNED:  # a build failure costs speed, never results: say so once
        _WARNED.append(why)
        warnings.warn(f"snowjax: the native step kernel is not available ({why}); the step "
                      "runs on XLA (same physics, slower)", RuntimeWarning, stacklevel=2)
    return "xla"


_WARNED: list = []


def _advance(state: State, params, ctx: _Context, token):
    """Forces, leapfrog update and failure bits of one step (XLA): (position, velocity,
    omega, displacement, history, error bits [] int32, criterion of the new displacement)."""
    system, config = ctx.system, ctx.config
    mobile, dt, dtype = system.mobile, config.dt, state.position.dtype
    n, n_rows = state.position.shape[0], ctx.n_rows
    f_row, t_row, res = _table_forces(state, state.neighbors.nbr, n_rows, system, params,
                                      config, ctx.rule, ctx.space.wrap, token)
    pad = n - n_rows
    force = jnp.concatenate([f_row, jnp.zeros((pad, 2), dtype)]) if pad else f_row
    torque = jnp.concatenate([t_row, jnp.zeros((pad,), dtype)]) if pad else t_row

    acc = force / system.mass[:, None] + _gravity(params, dtype)[None, :]
    alpha = torque / system.inertia
    velocity = jnp.where(mobile[:, None], state.velocity + dt * acc, 0.0)
    omega = jnp.where(mobile, state.angular_velocity + dt * alpha, 0.0)
    dx = dt * velocity
    position = ctx.space.shift(state.position, dx)

    bad = ~(jnp.all(jnp.isfinite(position)) & jnp.all(jnp.isfinite(velocity)))
    runaway = (jnp.max(_row_reduce(res.overlap_ratio, jnp.maximum))
               > config.max_overlap_ratio)
    # a flowing disk below the ground-disk centres has gone through the ground row
    runaway = runaway | jnp.any(mobile & (position[:, 1] < 0.0))
    err = (jnp.where(bad, ErrorCode.NAN, 0) | jnp.where(runaway, ErrorCode.OVERLAP, 0))
    displacement = state.displacement + dx
    # the criterion and the list only decide which pairs are looked at: not differentiated
    # (the sqrt in the criterion has an infinite derivative at zero displacement)
    crit = ctx.builder.criterion(jax.lax.stop_gradient(displacement), state.band)
    return (position, velocity, omega, displacement, res.history, err.astype(jnp.int32), crit)


def _gravity(params, dtype):
    return jnp.stack([params.gravity * jnp.sin(params.slope),
                      -params.gravity * jnp.cos(params.slope)]).astype(dtype)


def _native_advance(state: State, params, ctx: _Context):
    """:func:`_advance` as one native kernel call (:mod:`snowjax.native`), with the XLA
    step's derivatives."""
    out = _native_differentiable(state, params, ctx)
    return (*out[:5], out[5].astype(jnp.int32), jax.lax.stop_gradient(out[6]))


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _native_differentiable(state: State, params, ctx: _Context):
    from . import native
    from .rules import SmoothRule

    system, config, dtype = ctx.system, ctx.config, state.position.dtype
    width = ctx.rule.width if isinstance(ctx.rule, SmoothRule) else 1.0
    g = _gravity(params, dtype)
    loads = (params.youngs_modulus, params.bond_youngs_modulus, params.stiffness_ratio,
             params.friction, params.ground_friction, params.damping_normal,
             params.damping_shear, params.bond_force, params.bond_strength,
             params.shear_strength_ratio, g[0], g[1], width)  # native.PARAM_FIELDS
    vec = jnp.stack([jnp.asarray(v, dtype) for v in loads])
    h = state.history
    shapes = [state.position, state.velocity, state.angular_velocity, state.displacement, *h]
    out_types = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in shapes]
    out_types += [jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((), dtype)]
    # The state's arrays are updated in place (the kernel reads each slot and disk before it
    # writes it), so a loop carries them without a copy per step. Under vmap every input gets
    # the batch axes and the kernel runs the members on native.threads() threads.
    alias = {0: 0, 1: 1, 2: 2, 3: 3, 12: 4, 13: 5, 14: 6, 15: 7, 16: 8}
    call = jax.ffi.ffi_call(native.TARGET, out_types, vmap_method="broadcast_all",
                            input_output_aliases=alias)
    out = call(state.position, state.velocity, state.angular_velocity, state.displacement,
               jnp.asarray(system.radius, dtype), jnp.asarray(system.mass, dtype),
               jnp.asarray(system.inertia, dtype), jnp.asarray(system.mobile, jnp.int32),
               state.neighbors.nbr.astype(jnp.int32), state.neighbors.nb_radius.astype(dtype),
               state.neighbors.nb_mass.astype(dtype), state.neighbors.nb_mobile.astype(bool),
               *h, vec, state.step.astype(jnp.int32),
               state.band.astype(jnp.int32),
               dt=np.float64(config.dt), length=np.float64(config.length),
               max_overlap=np.float64(config.max_overlap_ratio),
               moment_factor=np.float64(config.bond_moment_factor),
               ball=np.int64(config.ground_damping_mass == "ball"),
               bond_dashpot=np.int64(config.bonded_dashpot == "linear+bond"),
               dp_mode=np.int64(config.dp_mode),
               after_breakage=np.int64(config.bond_formation == "after-breakage"),
               interval=np.int64(config.formation_interval),
               rule=np.int64(isinstance(ctx.rule, SmoothRule)),
               nan_bit=np.int64(ErrorCode.NAN), overlap_bit=np.int64(ErrorCode.OVERLAP),
               n_bands=np.int64(ctx.builder.n_bands),
               zone_bands=np.int64(ctx.builder.zone_bands),
               ground_ratio=np.float64(ctx.builder.ground_ratio),
               threads=np.int64(native.threads()))
    return (*out[:4], ContactHistory(*out[4:9]), out[9].astype(dtype), out[10])


@_native_differentiable.defjvp
def _native_jvp(ctx: _Context, primals, tangents):
    def xla(state, params):
        out = _advance(state, params, ctx, state.step)
        return (*out[:5], out[5].astype(state.position.dtype), out[6])

    return jax.jvp(xla, primals, tangents)


def _table_forces(state: State, nbr, n_rows: int, system: System, params, config: Config, rule,
                  wrap, token):
    """Force [R, 2] and torque [R] on every rowed disk, and the PairTerms of the owned slots.

    Slot (k, i) holds pair (i, j = nbr[k, i]), evaluated in the canonical order (lower index
    first, so its history means the same as in a pair list). The owner adds its end of the
    force; the other end's share is gathered through the reverse index.
    """
    n = state.position.shape[0]
    table = state.neighbors
    first = jnp.arange(n_rows)[None, :] < nbr  # the owner is the pair's lower index
    cols = (state.position[:, 0], state.position[:, 1], state.velocity[:, 0],
            state.velocity[:, 1], state.angular_velocity)
    jc = jnp.minimum(nbr, n - 1)
    others = [v[jc] for v in cols] + [table.nb_radius, table.nb_mass, table.nb_mobile]
    mine = [v[None, :n_rows] for v in cols + (system.radius, system.mass, system.mobile)]
    lo = [jnp.where(first, a, b) for a, b in zip(mine, others, strict=True)]
    hi = [jnp.where(first, b, a) for a, b in zip(mine, others, strict=True)]
    bx, by = wrap(lo[0] - hi[0]), lo[1] - hi[1]

    def stage(fn, *args):  # each stage of the law computed once, into buffers
        return stored(fn(*args), token >= 0)

    res = pair_law(bx, by, PairEnd(*lo[2:]), PairEnd(*hi[2:]), nbr < n, state.history, params,
                   config, rule, stage, step=state.step)

    def shares(res):
        return (jnp.where(first, res.fx, -res.fx),  # on the owner
                jnp.where(first, res.fy, -res.fy),
                jnp.where(first, res.torque_i, res.torque_j),
                jnp.where(first, -res.fx, res.fx),  # on the other end
                jnp.where(first, -res.fy, res.fy),
                jnp.where(first, res.torque_j, res.torque_i))

    own = stored(shares(res), token >= 0)
    # the non-owner's share, gathered from the owner's slot (flat index k * R + j)
    flat = table.rev_slot * n_rows + jnp.minimum(table.rev_row, n_rows - 1)
    has = table.rev_row < n
    back = [jnp.where(has, own[c].reshape(-1)[flat], 0.0) for c in (3, 4, 5)]
    force_x, force_y, torque = (_row_reduce(own[c]) + _row_reduce(back[c])
                                for c in range(3))
    return jnp.stack([force_x, force_y], axis=1), torque, res


def _row_reduce(v, op=jnp.add):
    """Reduce [K, R] over the slot axis as K - 1 elementwise ops on [R] (XLA's CPU backend
    fuses a reduce over a leading axis with its producers without vectorising it)."""
    out = v[0]
    for k in range(1, v.shape[0]):
        out = op(out, v[k])
    return out
