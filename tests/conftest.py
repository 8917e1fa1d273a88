"""Strict JAX settings for the whole test suite.

x64 is enabled so that tests which check gradients or conservation can ask for float64; the
simulator itself takes its dtype from the static configuration, so fp32 paths stay fp32.
"""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
