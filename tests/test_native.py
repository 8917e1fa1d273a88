"""The native step kernel (snowjax.native) against the XLA step it replaces."""

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax import native
from snowjax.params import Config, ParameterError, Params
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


def test_a_float_step_moves_the_other_ends_values_as_the_xla_step():
    # The tests above run the double kernel; the float one is a separate instantiation (its
    # own vector code). One step from the same state: the velocity and spin changes agree with
    # the XLA step's to rounding (the float step's forces differ from XLA's by ~1e-6 of their
    # scale), while a value gathered from the wrong disk or field changes them by order one
    # (a transposed gather that swapped vx and vy failed it at 0.11, against 1e-4 allowed).
    cfg, system, pos, vel, _ = _column()
    cfg = cfg.replace(dtype="float32")
    params = Params(bond_force=40.0, bond_strength=3e3).astype(jnp.float32)
    pos, vel = pos.astype(jnp.float32), vel.astype(jnp.float32)
    out = []
    for kernel in ("xla", "native"):
        sim = simulator(system, cfg.replace(step_kernel=kernel), ExactRule())
        st = sim.init_fn(pos, vel, omega=jnp.linspace(-3.0, 3.0, pos.shape[0], dtype=jnp.float32))
        new = jax.jit(sim.step_fn)(st, params)
        assert int(new.error) == 0
        out.append((np.asarray(new.velocity - st.velocity, np.float64),
                    np.asarray(new.angular_velocity - st.angular_velocity, np.float64)))
    (dv_x, dw_x), (dv_n, dw_n) = out
    assert np.max(np.abs(dv_x)) > 1e-3 and np.max(np.abs(dw_x)) > 1e-2  # contacts act
    np.testing.assert_allclose(dv_n, dv_x, rtol=0, atol=1e-4 * np.max(np.abs(dv_x)))
    np.testing.assert_allclose(dw_n, dw_x, rtol=0, atol=1e-4 * np.max(np.abs(dw_x)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_kernels_exp_is_within_two_ulp_over_its_range(dtype):
    # The smooth rule's logistics use the kernel's own exp (a polynomial, no libm call, so
    # that the pair loop vectorises). The fp64 step test above cannot see the float one, and
    # a float step differs from XLA's by the conditioning of the forces (1e-4 on a bond state,
    # measured), far above an exp error. So the exp is checked alone, against numpy's exp in
    # double (float) or in long double (double): within 2 ulp of the result, over the range
    # the kernel clamps to. One coefficient 1 % off (1/119 for 1/120 in float) shows at 7 ulp.
    hi = 88.0 if dtype == np.float32 else 709.0
    x = np.linspace(-hi + 1.0, hi - 1.0, 400_001).astype(dtype)
    got = native.kernel_exp(x)
    assert got.dtype == dtype
    if dtype == np.float32:
        want = np.exp(x.astype(np.float64))
    else:
        want = np.exp(x.astype(np.longdouble))
    err = np.abs(got.astype(want.dtype) - want) / np.spacing(want.astype(dtype))
    assert float(err.max()) <= 2.0, float(err.max())
    np.testing.assert_array_equal(native.kernel_exp(np.zeros(3, dtype)), np.ones(3, dtype))
    with pytest.raises(ValueError, match="float32 or float64"):
        native.kernel_exp(np.arange(3))


def test_the_built_pair_law_is_vector_code():
    # The law is written so that GCC vectorises it; session 19's lambda silently stopped that
    # and the step ran 2.5-2.9 times slower. Packed square roots are the vector form's mark
    # (the law takes at least one per pair). The double smooth law does not vectorise (its
    # rounding needs a double -> int64 vector conversion that AVX2 lacks), so it is not required.
    from snowjax.native.vector_check import pair_law_vectorized

    checks = pair_law_vectorized()
    if checks is None:
        pytest.skip("needs x86-64 and objdump")
    kinds = [f"{t} {r}{d}" for t in ("float", "double") for r in ("exact", "smooth")
             for d in ("", " bond dashpot")]
    assert sorted(checks) == sorted(kinds)  # every instantiation found in the library
    required = [k for k in kinds if not k.startswith("double smooth")]
    assert {k: checks[k] for k in required} == dict.fromkeys(required, True)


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
        want = sim.builder.criterion(st.displacement, st.band)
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


@pytest.mark.parametrize("length", [0.96, 0.24, 0.16], ids=["8-cells", "2-cells", "1-cell"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_the_native_rebuild_equals_the_xla_build_and_remap_bit_for_bit(length, dtype):
    # Random disks in a box (the build does not care about overlaps), random bonds, then
    # moves of up to three skins and a squeeze, so that pairs enter, leave and change owner,
    # bonded pairs stay listed beyond the cutoff, rows overflow and bonded pairs are lost: every
    # table field, the carried history and the error bits must be those of
    # TableBuilder.rebuild + remap_table_history exactly.
    from snowjax.system import make_system
    from snowjax.table import bonded_rows, native_rebuild, remap_table_history

    rng = np.random.default_rng(7)
    cfg = Config(length=length, height=0.6, dtype=dtype)
    n_flow = int(60 * length / 0.96) + 12
    ground = np.stack([(np.arange(cfg.n_ground) + 0.5) * 2 * cfg.ground_radius,
                       np.zeros(cfg.n_ground)], -1)
    flow = np.stack([rng.uniform(0, length, n_flow), rng.uniform(0.05, 0.5, n_flow)], -1)
    radius = np.concatenate([rng.uniform(0.034, 0.046, n_flow), np.full(cfg.n_ground, 0.04)])
    system = make_system(radius, np.arange(radius.size) < n_flow, cfg)
    sim = simulator(system, cfg.replace(step_kernel="xla"), ExactRule())
    dt = jnp.dtype(dtype)
    st = sim.init_fn(jnp.asarray(np.concatenate([flow, ground]), dt),
                     jnp.zeros((radius.size, 2), dt))
    valid = np.asarray(st.neighbors.nbr) < radius.size
    history = st.history._replace(**{
        f: jnp.asarray(np.where(valid, rng.normal(size=valid.shape), 0.0), dt)
        for f in ("shear", "bond_normal", "bond_shear", "bond_moment")},
        bond=jnp.asarray(valid & (rng.uniform(size=valid.shape) < 0.5), dt))
    st = st._replace(history=history)
    b = sim.builder
    xla = jax.jit(lambda s: (lambda t: (t, *remap_table_history(s.neighbors, s.history, t)))(
        b.rebuild(s.position, s.neighbors, bonded_rows(s.neighbors, s.history.bond))))
    nat = jax.jit(lambda s: native_rebuild(b, s.position, s.neighbors, s.history))
    lost = overflow = far = 0
    squeeze = jnp.asarray(np.where(np.arange(radius.size)[:, None] < n_flow, [1.0, 0.3], 1.0),
                          dt)
    for scale in (0.0, 0.01, 0.03, 0.07, None):  # None: squeezed, so that rows overflow
        moved = (st.position * squeeze if scale is None else
                 st.position + jnp.asarray(rng.uniform(-scale, scale, st.position.shape), dt))
        s = st._replace(position=moved.at[:, 0].set(jnp.mod(moved[:, 0], length)))
        (ta, ha, ea), (tb, hb, eb) = xla(s), nat(s)
        for f in ("nbr", "nb_radius", "nb_mass", "nb_mobile", "rev_slot", "rev_row",
                  "did_buffer_overflow"):
            np.testing.assert_array_equal(getattr(tb, f), getattr(ta, f), err_msg=f)
        for x, y, f in zip(ha, hb, ha._fields, strict=True):
            np.testing.assert_array_equal(y, x, err_msg=f)
        assert int(ea) == int(eb)
        lost += int(ea) == ErrorCode.BOND_LOST
        overflow += bool(ta.did_buffer_overflow)
        nbr, p = np.asarray(ta.nbr), np.asarray(s.position, float)
        i = np.broadcast_to(np.arange(nbr.shape[1]), nbr.shape)[nbr < radius.size]
        j = nbr[nbr < radius.size]
        dx = p[j, 0] - p[i, 0]
        dx -= length * np.round(dx / length)
        gap = np.hypot(dx, p[j, 1] - p[i, 1]) - radius[i] - radius[j]
        far += int(np.sum(gap > cfg.skin * (1 + 1e-6)))
    assert lost >= 1 and overflow >= 1 and far >= 1  # every outcome was exercised


@pytest.mark.parametrize("threads", ["1", "2", "5"])
def test_a_batch_steps_each_member_as_alone_through_the_in_place_kernel(threads, monkeypatch):
    # the kernel runs the members of a batch on native.threads() threads (5: more threads
    # than members) and updates the state in place; a batch with a shared (unbatched) state
    # and one with batched states must both equal the members stepped alone, bit for bit, and
    # the inputs must stay intact
    monkeypatch.setenv(native.THREADS_ENV, threads)
    assert native.threads() == int(threads)
    cfg, system, pos, vel, params = _column()
    sim = simulator(system, cfg.replace(step_kernel="native"), ExactRule())
    st = sim.init_fn(pos, vel)
    before = np.asarray(st.position).copy()
    mus = jnp.array([0.2, 0.6, 0.9], F64)
    shared = jax.jit(jax.vmap(lambda m: sim.step_fn(st, params._replace(ground_friction=m))))(mus)
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), st)
    run = jax.jit(jax.vmap(lambda s, m: jax.lax.fori_loop(
        0, 200, lambda i, s: sim.step_fn(s, params._replace(ground_friction=m)), s)))
    batched = run(states, mus)
    np.testing.assert_array_equal(st.position, before)
    for k, m in enumerate(mus):
        p = params._replace(ground_friction=m)
        one = jax.jit(sim.step_fn)(st, p)
        np.testing.assert_array_equal(shared.velocity[k], one.velocity)
        alone = jax.jit(lambda s, p=p: jax.lax.fori_loop(
            0, 200, lambda i, s: sim.step_fn(s, p), s))(st)
        np.testing.assert_array_equal(batched.velocity[k], alone.velocity)
        np.testing.assert_array_equal(batched.history.shear[k], alone.history.shear)
    assert not np.array_equal(batched.velocity[0], batched.velocity[2])


@pytest.mark.parametrize("raw", ["0", "-2", "two"])
def test_a_bad_thread_count_is_refused(raw, monkeypatch):
    monkeypatch.setenv(native.THREADS_ENV, raw)
    with pytest.raises(ValueError, match="SNOWJAX_KERNEL_THREADS must be a positive integer"):
        native.threads()
