"""A compiler barrier: a stage computed once, into buffers, before any of its consumers.

XLA's CPU backend fuses cheap elementwise chains into every consumer that needs them, and so
recomputes a shared chain once per consumer: the pair law has a dozen consumers, the table
build's candidate mask ten. A stage computed inside the branch of a conditional whose predicate
the compiler cannot evaluate (true at run time) is computed once, straight into the
conditional's result buffers, and its operands are buffers too. Under ``vmap`` with a batched
predicate the conditional becomes a select: the same values, without the barrier, so batched
callers pass an unbatched predicate. Measurements: docs/PERFORMANCE.md.
"""

import jax
import jax.numpy as jnp

__all__ = ["computed"]


def computed(fn, pred, *args):
    """``fn(*args)`` (a PyTree of arrays), computed behind a barrier; ``pred`` a runtime bool
    that is true. Differentiable (forward and reverse) like ``fn`` itself.

    Example::

        kin = computed(kinematics, state.step >= 0, bx, by, a, b)
    """
    out = jax.eval_shape(fn, *args)
    return jax.lax.cond(
        pred, lambda a: fn(*a),
        lambda a: jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), out), args)
