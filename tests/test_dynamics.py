"""Whole-step facts: conservation, history across rebuilds and the periodic wrap, failures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.neighbors import displacement_criterion
from snowjax.rollout import Runner, SimulationError
from snowjax.space import strip
from snowjax.state import ErrorCode

from .helpers import config64, free_params, make_sim, random_gas, run_steps


def gas(seed=0, n=60, cfg=None, speed=1.5):
    cfg = cfg or config64(length=1.6, dt=2e-5)
    pos, radii, vel = random_gas(n=n, length=cfg.length, seed=seed, speed=speed)
    system, sim = make_sim(radii, np.ones(n, bool), cfg)
    return system, sim, sim.init_fn(pos, vel), cfg


def momentum(state, system):
    m = system.mass[:, None]
    return np.asarray(jnp.sum(m * state.velocity, axis=0))


def bond_events(sim, st, p, n):
    """Run n steps; count, per step, the table slots whose bond formed (0 -> 1) or broke
    (1 -> 0) within the step (steps that rebuilt the table are not compared)."""

    def body(s, _):
        s1 = sim.step_fn(s, p)
        same = s1.rebuilds == s.rebuilds
        b0, b1 = s.history.bond > 0.5, s1.history.bond > 0.5
        formed = jnp.where(same, jnp.sum(~b0 & b1), 0)
        broke = jnp.where(same, jnp.sum(b0 & ~b1), 0)
        return s1, (formed, broke)

    st, (formed, broke) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(st)
    return st, int(jnp.sum(formed)), int(jnp.sum(broke))


def test_linear_momentum_conserved_with_contacts_and_bonds():
    system, sim, st, cfg = gas()
    p = free_params(bond_force=20.0, bond_strength=3e3)  # bonds form and break
    p0 = momentum(st, system)
    st, formed, broke = bond_events(sim, st, p, 4000)
    assert int(st.error) == 0
    assert float(jnp.sum(st.history.bond)) > 0  # bonds are there at the end
    assert formed > 0 and broke > 0, (formed, broke)  # and bonds were made and broken
    np.testing.assert_allclose(momentum(st, system), p0, atol=1e-10 * np.abs(p0).sum() + 1e-11)


def test_angular_momentum_conserved_without_wrap():
    # a small cluster in the middle of a long period: no disk crosses the boundary
    cfg = config64(length=6.4, dt=2e-5)
    pos, radii, vel = random_gas(n=30, length=1.0, seed=3, speed=1.0)
    pos[:, 0] += 2.5
    system, sim = make_sim(radii, np.ones(30, bool), cfg)
    st = sim.init_fn(pos, vel)
    p = free_params(bond_force=20.0, bond_strength=3e3)

    def L(s):
        m = system.mass
        r, v = s.position, s.velocity
        return float(jnp.sum(m * (r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0]))
                     + jnp.sum(system.inertia * s.angular_velocity))

    def body(s, _):
        s = sim.step_fn(s, p)
        live = s.pairs[0] < s.position.shape[0]
        h = s.pair_history
        return s, (jnp.sum(jnp.where(live, h.bond, 0.0)), jnp.sum(live & (h.shear != 0)))

    st = run_steps(sim, st, p, 2000)
    l0 = L(st)
    st2, (bonds, contacts) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=2000))(st)
    assert int(st2.error) == 0
    # contacts and bonds acted during the measured window
    assert int(jnp.max(contacts)) >= 1 and float(jnp.max(bonds)) >= 1
    # the lever arms add up to d, so L is conserved to round-off: measured 5e-15 of the scale
    m, r, v = system.mass, st.position, st.velocity
    scale = float(jnp.sum(jnp.abs(m * (r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0]))))
    assert abs(L(st2) - l0) < 1e-10 * scale


def test_history_survives_forced_rebuilds():
    """Rebuilding the neighbour list every step gives the same trajectory."""
    cfg = config64(length=1.6, dt=2e-5)
    system, sim, st, _ = gas(cfg=cfg, n=60, speed=1.0)
    p = free_params(bond_force=20.0, bond_strength=3e3)
    st = run_steps(sim, st, p, 500)  # get contacts, shear springs and bonds going

    def forced(s):
        s = sim.rebuild_fn(s)
        return sim.step_fn(s, p)

    a = run_steps(sim, st, p, 300)
    b = jax.jit(lambda s: jax.lax.fori_loop(0, 300, lambda k, s: forced(s), s))(st)
    assert int(a.error) == 0 and int(b.error) == 0
    assert float(jnp.sum(jnp.abs(a.history.shear))) > 0
    assert float(jnp.sum(a.history.bond)) > 0
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), atol=1e-11)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), atol=1e-8)
    # the bonded pairs are the same set
    def bonded(s):
        n = s.position.shape[0]
        i, j = np.asarray(s.pairs)
        bb = np.asarray(s.pair_history.bond) > 0.5
        return sorted(zip(i[bb & (i < n)], j[bb & (i < n)], strict=True))

    assert bonded(a) == bonded(b)

    def by_pair(s):  # pair -> its history, whatever slot holds it
        n = s.position.shape[0]
        i, j = np.asarray(s.pairs)
        h = np.stack([np.asarray(x) for x in s.pair_history], axis=1)
        return {(a_, b_): h[c] for c, (a_, b_) in enumerate(zip(i, j, strict=True)) if a_ < n}

    ha, hb = by_pair(a), by_pair(b)
    for pair in set(ha) | set(hb):
        za, zb = ha.get(pair, np.zeros(5)), hb.get(pair, np.zeros(5))
        np.testing.assert_allclose(zb, za, atol=1e-6, err_msg=str(pair))


def test_forces_identical_across_the_periodic_boundary():
    """A configuration and the same one translated by 0.5 m (other pairs now straddle the
    boundary) give the same forces and history evolution."""
    cfg = config64(length=1.6, dt=2e-5)
    system, sim, st, _ = gas(cfg=cfg, n=60, speed=1.0)
    p = free_params(bond_force=20.0, bond_strength=3e3)
    st = run_steps(sim, st, p, 500)
    sp = strip(cfg.length)
    shifted = st._replace(position=sp.shift(st.position, jnp.array([[0.5, 0.0]])))
    shifted = sim.rebuild_fn(shifted)
    a = run_steps(sim, sim.rebuild_fn(st), p, 200)
    b = run_steps(sim, shifted, p, 200)
    d = sp.displacement(b.position, a.position)
    np.testing.assert_allclose(np.asarray(d[:, 0]), 0.5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(d[:, 1]), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), atol=1e-7)


def test_criterion_ignores_uniform_translation_and_sees_relative_motion():
    cfg = config64()
    n = 4
    band = jnp.array([0, 0, 1, 1])
    mobile = jnp.ones(n, bool)
    uniform = jnp.tile(jnp.array([[0.5, 0.0]]), (n, 1))
    assert float(displacement_criterion(uniform, band, mobile, 4)) == pytest.approx(0.0)
    sheared = jnp.array([[0.0, 0.0], [0.0, 0.0], [0.01, 0.0], [0.01, 0.0]])
    assert float(displacement_criterion(sheared, band, mobile, 4)) == pytest.approx(0.01)
    jitter = jnp.array([[0.0, 0.003], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert float(displacement_criterion(jitter, band, mobile, 4)) == pytest.approx(0.006)
    del cfg


def test_criterion_bounds_how_far_any_two_disks_close_in_including_fixed_ones():
    """The guarantee of docs/MODEL.md §8: for two disks in the same or adjacent bands, not both
    fixed, |Delta_i - Delta_j| <= criterion. A fixed disk does not move, so a block sliding
    over the ground row closes in on it by the slide: before 2026-12-21 only flowing disks
    counted, the criterion of a rigid slide was 0, and contacts with the ground were missed."""
    rng = np.random.default_rng(0)
    n, n_bands = 60, 5
    for trial in range(50):
        band = rng.integers(0, n_bands, n)
        mobile = rng.random(n) < 0.7
        disp = rng.normal(0.0, 0.01, (n, 2)) + np.array([rng.normal(0.0, 0.3), 0.0])
        disp[~mobile] = 0.0  # a fixed disk never moves
        c = float(displacement_criterion(jnp.asarray(disp), jnp.asarray(band, jnp.int32),
                                         jnp.asarray(mobile), n_bands))
        i, j = np.triu_indices(n, 1)
        near = (np.abs(band[i] - band[j]) <= 1) & (mobile[i] | mobile[j])
        gap = np.linalg.norm(disp[i] - disp[j], axis=1)[near]
        assert gap.max() <= c * (1 + 1e-12), (trial, gap.max(), c)
    # a rigid slide by 0.02 m over a fixed row in the same band: the slide itself
    band = jnp.zeros(4, jnp.int32)
    mobile = jnp.array([True, True, False, False])
    slide = jnp.array([[0.02, 0.0], [0.02, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert float(displacement_criterion(slide, band, mobile, 1)) == pytest.approx(0.02)
    # and over a row of its own (a band of fixed disks only, mean 0) below it
    band = jnp.array([1, 1, 0, 0], jnp.int32)
    assert float(displacement_criterion(slide, band, mobile, 2)) == pytest.approx(0.02)


def test_fast_uniform_flow_does_not_rebuild_every_step():
    """A column translating at 30 m/s needs no rebuilds (relative criterion)."""
    cfg = config64(length=1.6, dt=2e-5)
    system, sim, st, _ = gas(cfg=cfg, n=60, speed=0.0)
    st = st._replace(velocity=st.velocity.at[:, 0].set(30.0))
    p = free_params()
    nb0 = st.neighbors.idx
    st = run_steps(sim, st, p, 200)  # 0.12 m of travel, > skin
    assert int(st.error) == 0
    assert int(st.rebuilds) == 0
    np.testing.assert_array_equal(np.asarray(st.neighbors.idx), np.asarray(nb0))


def test_neighbor_overflow_is_detected_and_reallocated():
    cfg = config64(length=1.6, dt=2e-5, capacity_multiplier=1.0)
    # dilute start: few pairs at allocation, then compress by a converging flow
    pos, radii, vel = random_gas(n=60, length=1.6, seed=1)
    system, sim = make_sim(radii, np.ones(60, bool), cfg)
    vel = np.zeros_like(pos)
    vel[:, 1] = -3.0 * (pos[:, 1] - pos[:, 1].mean())  # squeeze towards the mid-line
    st = sim.init_fn(pos, vel)
    cap0 = st.neighbors.idx.shape[1]
    runner = Runner(sim, free_params(), st, chunk_steps=2000)
    for _ in range(3):
        runner.run_chunk()
    assert runner.reallocations >= 1
    assert runner.state.neighbors.idx.shape[1] > cap0
    assert int(runner.state.error) == 0


def test_nan_is_caught_with_step_and_time():
    system, sim, st, cfg = gas()
    st = st._replace(velocity=st.velocity.at[3, 0].set(jnp.nan))
    runner = Runner(sim, free_params(), st, chunk_steps=50)
    with pytest.raises(SimulationError) as e:
        runner.run_chunk()
    assert e.value.step == 1
    assert e.value.code & ErrorCode.NAN
    assert "t = " in str(e.value)


def test_runaway_overlap_is_caught():
    """Two disks slammed together at 200 m/s: the overlap passes the smaller radius."""
    cfg = config64(length=3.2, dt=2e-5)
    system, sim = make_sim([0.04, 0.04], [True, True], cfg)
    st = sim.init_fn(np.array([[1.0, 1.0], [1.081, 1.0]]), np.array([[200.0, 0.0], [-200.0, 0.0]]))
    runner = Runner(sim, free_params(), st, chunk_steps=200)
    with pytest.raises(SimulationError) as e:
        runner.run_chunk()
    assert e.value.code & ErrorCode.OVERLAP
    # the same collision at 2 m/s is fine
    st = sim.init_fn(np.array([[1.0, 1.0], [1.081, 1.0]]), np.array([[2.0, 0.0], [-2.0, 0.0]]))
    Runner(sim, free_params(), st, chunk_steps=200).run_chunk()
