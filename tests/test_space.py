"""The strip's round-based periodic wrap agrees with jax-md's mod-based one."""

import jax.numpy as jnp
import numpy as np

from snowjax.space import strip


def test_round_wrap_matches_jax_md():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(0, 3.2, (500, 2)))
    b = jnp.asarray(rng.uniform(0, 3.2, (500, 2)))
    ours = strip(3.2).displacement(a, b)
    ref = strip(3.2, use_jax_md_wrap=True).displacement(a, b)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), atol=1e-12)
    assert float(jnp.max(jnp.abs(ours[:, 0]))) <= 1.6 + 1e-12
    np.testing.assert_array_equal(np.asarray(ours[:, 1]), np.asarray(a[:, 1] - b[:, 1]))


def test_shift_wraps_x_only():
    sp = strip(3.2)
    r = sp.shift(jnp.array([[3.1, 1.0], [0.05, 2.0]]), jnp.array([[0.2, -0.5], [-0.1, 0.5]]))
    np.testing.assert_allclose(np.asarray(r), [[0.1, 0.5], [3.15, 2.5]], atol=1e-12)
    ref = strip(3.2, use_jax_md_wrap=True).shift(jnp.array([[3.1, 1.0]]), jnp.array([[0.2, 0.0]]))
    np.testing.assert_allclose(np.asarray(ref), [[0.1, 1.0]], atol=1e-12)
