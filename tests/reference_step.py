"""The pre-table step, kept as an independent reference: every pair i < j in one list (no
neighbour search, no rebuilds), the pair law over the list and one scatter-add of forces and
torques. Same leapfrog as :mod:`snowjax.step`."""

import jax
import jax.numpy as jnp
import numpy as np

from snowjax.forces import pair_interactions
from snowjax.space import strip
from snowjax.state import ContactHistory


def all_pairs(n: int):
    i, j = np.triu_indices(n, 1)
    return jnp.asarray(np.stack([i, j]).astype(np.int32))


def reference_run(system, config, rule, params, position, velocity, omega, history, pairs,
                  n_steps: int):
    """(position, velocity, omega, history) after ``n_steps`` of the scatter-add step."""
    n = position.shape[0]
    space = strip(config.length)
    dt = config.dt
    mobile = system.mobile

    def step(carry, _):
        pos, vel, om, hist = carry
        res = pair_interactions(pos, vel, om, hist, pairs, system, params, config, rule,
                                space.displacement)
        idx = jnp.concatenate([pairs[0], pairs[1]])
        ft = jnp.concatenate([
            jnp.concatenate([res.force, res.torque_i[:, None]], axis=1),
            jnp.concatenate([-res.force, res.torque_j[:, None]], axis=1)])
        acc3 = jnp.zeros((n, 3), pos.dtype).at[idx].add(ft)
        g = jnp.stack([params.gravity * jnp.sin(params.slope),
                       -params.gravity * jnp.cos(params.slope)]).astype(pos.dtype)
        acc = acc3[:, :2] / system.mass[:, None] + g[None, :]
        vel = jnp.where(mobile[:, None], vel + dt * acc, 0.0)
        om = jnp.where(mobile, om + dt * acc3[:, 2] / system.inertia, 0.0)
        pos = space.shift(pos, dt * vel)
        return (pos, vel, om, res.history), None

    out, _ = jax.lax.scan(step, (position, velocity, omega, history), None, length=n_steps)
    return out


def zero_history(n_pairs: int, dtype):
    return ContactHistory.zeros((n_pairs,), dtype)
