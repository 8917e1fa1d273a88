"""A compiler barrier: values stored in buffers before any use, so XLA computes them once.

XLA's CPU backend fuses cheap elementwise chains into every consumer that needs them, and so
recomputes a shared chain once per consumer: the pair law has a dozen consumers, the table
build's candidate mask ten. The operands of a conditional are buffers. Passing a value through
one whose predicate the compiler cannot evaluate (true at run time) stops the recomputation.
Under ``vmap`` with a batched predicate the conditional becomes a select: the same values,
without the barrier. Measurements: docs/PERFORMANCE.md.
"""

import jax
import jax.numpy as jnp

__all__ = ["stored"]


@jax.custom_jvp
def stored(x, pred):
    """``x`` (a PyTree of arrays), unchanged; ``pred`` a runtime bool that is true.

    Example::

        kin = stored(kinematics(...), state.step >= 0)
    """
    return jax.lax.cond(pred, lambda v: v, lambda v: jax.tree_util.tree_map(jnp.zeros_like, v),
                        x)


@stored.defjvp
def _stored_jvp(primals, tangents):
    x, pred = primals
    return stored(x, pred), tangents[0]
