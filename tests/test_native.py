"""The native step kernel (snowjax.native) against the XLA step it replaces."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax import native
from snowjax.neighbors import displacement_criterion
from snowjax.params import Config, ParameterError
from snowjax.rules import ExactRule, SmoothRule
from snowjax.state import ErrorCode
from snowjax.step import needs_rebuild, simulator, step_kernel

from .test_table import _column

F64 = jnp.float64


@pytest.fixture(scope="module", autouse=True)
def _needs_native():
    if not native.available():
        if shutil.which("g++") is None:
            pytest.skip(f"no C++ compiler: {native.build_error()}")
        pytest.fail(f"the native kernel did not build: {native.build_error()}")


def _runs(n_steps, rule, **changes):
    """(XLA state, native state) after ``n_steps`` of the falling, bonding column, fp64."""
    cfg, system, pos, vel, params = _column()
    out = []
    for kernel in ("xla", "native"):
        sim = simulator(system, cfg.replace(step_kernel=kernel, **changes), rule)
        assert step_kernel(sim.config, rule) == kernel
        st = sim.init_fn(pos, vel)
        run = jax.jit(lambda s, sim=sim: jax.lax.fori_loop(
            0, n_steps, lambda i, s: sim.step_fn(s, params), s))
        out.append(run(st))
    return out


@pytest.mark.parametrize("rule", [ExactRule(), SmoothRule(0.05)], ids=["exact", "smooth"])
def test_native_and_xla_steps_agree_over_1500_steps_in_fp64(rule):
    # The kernel does the XLA step's arithmetic; it differs in the order of the per-disk sums
    # and uses reciprocals (1 ulp per operation). Over 1500 steps of this flow, with bonds
    # forming and breaking and 12 rebuilds, that grows to ~1e-13 m/s (measured): 1e-9 leaves
    # a margin of 1e4, while any wrong term shows at >= 1e-4.
    a, b = _runs(1500, rule)
    assert int(a.error) == 0 and int(b.error) == 0
    assert int(a.rebuilds) == int(b.rebuilds) >= 5
    np.testing.assert_allclose(b.position, a.position, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.velocity, a.velocity, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.angular_velocity, a.angular_velocity, rtol=0, atol=1e-7)
    for h_a, h_b, name in zip(a.history, b.history, a.history._fields, strict=True):
        scale = max(float(jnp.max(jnp.abs(h_a))), 1.0)
        np.testing.assert_allclose(h_b, h_a, rtol=0, atol=1e-9 * scale, err_msg=name)
    assert float(jnp.sum(a.history.bond > 0)) >= 10  # bonds are exercised


@pytest.mark.parametrize("changes", [
    dict(dp_mode=0), dict(dp_mode=1), dict(dp_mode=3), dict(ground_damping_mass="ball"),
    dict(bonded_dashpot="linear+bond"), dict(bond_formation="after-breakage"),
    dict(formation_interval=10), dict(bond_moment_factor=0.5),
], ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_every_model_choice_agrees(changes):
    a, b = _runs(400, ExactRule(), **changes)
    assert int(a.error) == int(b.error) == 0
    np.testing.assert_allclose(b.position, a.position, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.velocity, a.velocity, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b.history.bond, a.history.bond)


def test_failures_set_the_same_error_bits():
    cfg, system, pos, vel, params = _column()
    bad_vel = vel.at[3, 0].set(jnp.nan)
    sunk = pos.at[2, 1].set(-0.01)  # a flowing disk below the ground-disk centres
    crushed = pos.at[1].set(pos[0] + jnp.array([0.005, 0.0]))  # overlap ~ the radius
    for p, v, bit in ((pos, bad_vel, ErrorCode.NAN), (sunk, vel, ErrorCode.OVERLAP),
                      (crushed, vel, ErrorCode.OVERLAP)):
        errs = []
        for kernel in ("xla", "native"):
            sim = simulator(system, cfg.replace(step_kernel=kernel), ExactRule())
            errs.append(int(jax.jit(sim.step_fn)(sim.init_fn(p, v), params).error))
        assert errs[0] == errs[1] and errs[1] & bit, (errs, bit)


def test_the_state_carries_the_criterion_of_its_displacement():
    # each step leaves the criterion of the displacement it leaves (the kernel computes it in
    # its own loops); a rebuild zeroes both
    cfg, system, pos, vel, params = _column()
    for kernel in ("xla", "native"):
        sim = simulator(system, cfg.replace(step_kernel=kernel), ExactRule())
        st = jax.jit(lambda s, sim=sim: jax.lax.fori_loop(
            0, 300, lambda i, s: sim.step_fn(s, params), s))(sim.init_fn(pos, vel))
        want = displacement_criterion(st.displacement, st.band, system.mobile,
                                      sim.builder.n_bands)
        assert float(want) > 0.0
        np.testing.assert_allclose(st.criterion, want, rtol=1e-12, err_msg=kernel)
        assert bool(needs_rebuild(st, sim)) == bool(
            want >= (1 - cfg.rebuild_safety) * cfg.skin)
        fresh = sim.rebuild_fn(st)
        assert float(fresh.criterion) == 0.0 and not bool(needs_rebuild(fresh, sim))


def test_derivatives_and_batches_go_through_the_native_step():
    cfg, system, pos, vel, params = _column()
    sims = {k: simulator(system, cfg.replace(step_kernel=k), SmoothRule(0.05))
            for k in ("xla", "native")}
    st = sims["xla"].init_fn(pos, vel)

    def ke(sim, mu_p):  # the disks collide from step ~100 on
        s = jax.lax.fori_loop(0, 300, lambda i, s: sim.step_fn(s, params._replace(
            friction=mu_p)), st)
        return jnp.sum(s.velocity ** 2)

    g = {k: jax.grad(lambda m, sim=sim: ke(sim, m))(jnp.asarray(0.4, F64))
         for k, sim in sims.items()}
    assert np.isfinite(g["native"]) and g["native"] != 0.0
    np.testing.assert_allclose(g["native"], g["xla"], rtol=1e-9)
    # a batch of two members (different mu_g) equals each member stepped alone
    mus = jnp.array([0.2, 0.6], F64)
    sim = sims["native"]
    batched = jax.jit(jax.vmap(lambda m: sim.step_fn(st, params._replace(ground_friction=m))))(
        mus)
    for k, m in enumerate(mus):
        one = jax.jit(sim.step_fn)(st, params._replace(ground_friction=m))
        np.testing.assert_array_equal(batched.velocity[k], one.velocity)


def test_step_kernel_choices_are_checked():
    with pytest.raises(ParameterError, match="step_kernel must be one of"):
        Config(step_kernel="fortran")

    class OtherRule:  # any object with the rule interface
        survival = ExactRule.survival
        formation = ExactRule.formation

    # auto: the XLA step for other rules
    assert step_kernel(Config(step_kernel="auto"), OtherRule()) == "xla"
    with pytest.raises(ParameterError, match="knows the exact and smooth rules only"):
        step_kernel(Config(step_kernel="native"), OtherRule())
    assert step_kernel(Config(), ExactRule()) == "native"  # the default: auto
    assert step_kernel(Config(step_kernel="xla"), ExactRule()) == "xla"


def test_a_failed_build_falls_back_to_xla_with_a_warning(monkeypatch):
    from snowjax import step as step_module

    monkeypatch.setattr(native, "_state", {"ok": False, "error": "RuntimeError: no g++"})
    monkeypatch.setattr(step_module, "_WARNED", [])
    with pytest.warns(RuntimeWarning, match=r"\(RuntimeError: no g\+\+\); the step runs on XLA"):
        assert step_kernel(Config(step_kernel="auto"), ExactRule()) == "xla"
    with pytest.raises(ParameterError, match="no g"):
        step_kernel(Config(step_kernel="native"), ExactRule())
