"""Contact laws against analytic facts: restitution, Coulomb slip, bond strength, formation."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.contact import bond_geometry
from snowjax.params import Params
from snowjax.rules import ExactRule

from .helpers import (
    F64,
    config64,
    free_params,
    make_sim,
    pair_step,
    run_steps,
    two_disk_pair,
    zero_history,
)


def collide(beta, dt, dp_mode=2, v0=1.0, r=0.04):
    cfg = config64(dt=dt, dp_mode=dp_mode)
    system, sim = make_sim([r, r], [True, True], cfg)
    pos = np.array([[1.0, 1.0], [1.0 + 2 * r + 1e-4, 1.0]])
    vel = np.array([[v0, 0.0], [-v0, 0.0]])
    state = sim.init_fn(pos, vel)
    p = free_params(damping_normal=beta, damping_shear=beta)
    # the collision lasts pi / omega_d ~ 3 ms; run 20 ms
    state = run_steps(sim, state, p, int(0.02 / dt))
    v = np.asarray(state.velocity)
    assert int(state.error) == 0
    return (v[1, 0] - v[0, 0]) / (2 * v0)


@pytest.mark.parametrize("beta, dt, rel", [(0.1, 2e-6, 2e-3), (0.5, 2e-6, 2e-3), (0.8, 1e-6, 5e-3)])
def test_head_on_restitution_matches_linear_spring_dashpot(beta, dt, rel):
    # The scheme is first order in dt here (the contact ends inside a step); the relative error
    # grows with beta because the exit velocity is small: about 1e-3 at beta 0.5, 4e-3 at 0.8.
    e_theory = math.exp(-beta * math.pi / math.sqrt(1 - beta**2))
    e = collide(beta, dt=dt)
    assert e == pytest.approx(e_theory, rel=rel)


def test_restitution_converges_with_time_step():
    beta = 0.8
    e_theory = math.exp(-beta * math.pi / math.sqrt(1 - beta**2))
    errs = [abs(collide(beta, dt) - e_theory) for dt in (8e-6, 4e-6, 2e-6)]
    assert errs[0] / errs[1] > 1.4 and errs[1] / errs[2] > 1.4  # first order


def test_no_tension_dashpot_mode_gives_higher_restitution():
    # dp_mode 1 forbids tensile total normal force, so less energy is taken at separation.
    e0 = collide(0.5, 2e-6, dp_mode=0)
    e1 = collide(0.5, 2e-6, dp_mode=1)
    assert e1 > e0 + 0.01


def test_momentum_and_energy_bookkeeping_elastic():
    # beta = 0: elastic collision, e = 1 to the order of the scheme.
    assert collide(0.0, 2e-6) == pytest.approx(1.0, abs=1e-3)


def test_coulomb_slip_shear_force_caps_at_mu_fn():
    """Constant overlap and sliding velocity: the spring builds up, then slides at mu F_n."""
    system, cfg = two_disk_pair(mobile_j=False)  # j is a fixed (ground) disk
    mu_g = 0.3
    p = free_params(ground_friction=mu_g, damping_normal=0.0)
    r = 0.04
    overlap = 1e-3
    pos = np.array([[1.0, 2 * r - overlap], [1.0, 0.0]])  # i above j: n = +y, t = -x
    vt = 0.5  # tangential relative velocity along t
    vel = np.array([[-vt, 0.0], [0.0, 0.0]])
    h = zero_history()
    kn = float(p.youngs_modulus)
    ks = kn / float(p.stiffness_ratio)
    fn = kn * overlap
    steps_to_slip = mu_g * fn / (ks * vt * cfg.dt)
    shear = []
    for _ in range(int(steps_to_slip) + 20):
        res = pair_step(system, cfg, p, pos, vel, np.zeros(2), h)
        h = res.history
        shear.append(float(h.shear[0]))
    shear = np.array(shear)
    k = np.arange(1, shear.size + 1)
    stick = k < steps_to_slip - 1
    np.testing.assert_allclose(shear[stick], -ks * vt * cfg.dt * k[stick], rtol=1e-10)
    np.testing.assert_allclose(shear[-10:], -mu_g * fn, rtol=1e-12)
    # the total shear force (spring + slip-limited dashpot, dp_mode 2) is exactly Coulomb
    res = pair_step(system, cfg, p._replace(damping_shear=0.5), pos, vel, np.zeros(2), h)
    assert bool(res.sliding[0])
    assert float(res.shear_force[0]) == pytest.approx(-mu_g * fn, rel=1e-12)


def _bond_run(system, cfg, p, vel, omega, steps):
    """Bonded pair at zero gap, driven kinematically; returns bond state per step."""
    r = 0.04
    h = zero_history(bond=1.0)
    pos0 = np.array([[1.0, 1.0], [1.0 + 2 * r, 1.0]])
    states, sig, tau = [], [], []
    for k in range(steps):
        pos = pos0 + k * cfg.dt * np.asarray(vel)
        res = pair_step(system, cfg, p, pos, vel, omega, h)
        h = res.history
        states.append(float(h.bond[0]))
        sig.append(float(res.sigma[0]))
        tau.append(float(res.tau[0]))
    return np.array(states), np.array(sig), np.array(tau)


def _first_step_reaching(strength, per_step):
    """Index of the first step whose accumulated stress reaches ``strength`` (exact counting)."""
    k = 0
    while (k + 1) * per_step < strength:
        k += 1
    return k


@pytest.mark.parametrize("mode", ["tension", "shear", "bending"])
def test_bond_breaks_exactly_when_stress_reaches_strength(mode):
    system, cfg = two_disk_pair()
    sigma_b = 1.0e3
    p = free_params(bond_strength=sigma_b, bond_force=1e12, damping_normal=0.0,
                    damping_shear=0.0)
    g = bond_geometry(jnp.asarray(0.04, F64), jnp.asarray(0.04, F64), p.bond_youngs_modulus,
                      p.stiffness_ratio)
    u = 2.1e-3  # strength / per-step load is not an integer: no rounding tie
    if mode == "tension":
        # j moves away from i along +x: n = -x (from j to i), v_n = v_rel . n > 0 (opening)
        vel, omega = np.array([[0.0, 0.0], [u, 0.0]]), np.zeros(2)
        per_step = float(g.k_n) * u * cfg.dt / float(g.area)
        strength = sigma_b
        col = 0
    elif mode == "shear":
        vel, omega = np.array([[0.0, 0.0], [0.0, u]]), np.zeros(2)
        per_step = float(g.k_s) * u * cfg.dt / float(g.area)
        strength = 0.5 * sigma_b
        col = 1
    else:
        w = 0.05
        vel, omega = np.zeros((2, 2)), np.array([w, -w])
        per_step = float(g.k_rot) * 2 * w * cfg.dt * float(g.radius) / float(g.inertia)
        strength = sigma_b
        col = 0
    k_break = _first_step_reaching(strength, per_step)
    n_steps = k_break + 5
    bond, sig, tau = _bond_run(system, cfg, p, vel, omega, n_steps)
    stress = sig if col == 0 else tau
    broken_at = int(np.argmax(bond < 0.5))
    assert bond[:broken_at].min() == 1.0
    assert broken_at == k_break
    assert stress[broken_at] >= strength > stress[broken_at - 1]
    assert bond[broken_at:].max() == 0.0


def _press(system, cfg, p, overlap):
    r = 0.04
    pos = np.array([[1.0, 1.0], [1.0 + 2 * r - overlap, 1.0]])
    res = pair_step(system, cfg, p, pos, np.zeros((2, 2)), np.zeros(2), zero_history())
    return float(res.history.bond[0]), float(res.normal_force[0])


def test_bond_forms_only_above_formation_force():
    system, cfg = two_disk_pair()
    kn = 1.0e6
    f_a = 500.0
    p = free_params(bond_force=f_a, bond_strength=1e6)
    below, fb = _press(system, cfg, p, overlap=f_a / kn * (1 - 1e-6))
    above, fa_ = _press(system, cfg, p, overlap=f_a / kn * (1 + 1e-6))
    assert fb < f_a < fa_
    assert below == 0.0
    assert above == 1.0


def test_ground_disks_never_bond():
    system, cfg = two_disk_pair(mobile_j=False)
    p = free_params(bond_force=1.0, bond_strength=1e6)
    bond, fn = _press(system, cfg, p, overlap=1e-3)
    assert fn > 1.0
    assert bond == 0.0


def test_new_bond_starts_from_zero_load():
    system, cfg = two_disk_pair()
    p = free_params(bond_force=100.0, bond_strength=1e9)
    r = 0.04
    pos = np.array([[1.0, 1.0], [1.0 + 2 * r - 1e-3, 1.0]])
    vel = np.array([[0.0, 0.0], [-0.1, 0.0]])
    res = pair_step(system, cfg, p, pos, vel, np.zeros(2), zero_history())
    assert float(res.history.bond[0]) == 1.0
    assert float(res.history.bond_normal[0]) == 0.0
    # the next step loads it by kb_n A_b v dt
    res2 = pair_step(system, cfg, p, pos, vel, np.zeros(2), res.history)
    g = bond_geometry(jnp.asarray(r, F64), jnp.asarray(r, F64), p.bond_youngs_modulus,
                      p.stiffness_ratio)
    assert float(res2.history.bond_normal[0]) == pytest.approx(float(g.k_n) * 0.1 * cfg.dt,
                                                               rel=1e-12)


def test_exact_rule_is_strict_at_formation_threshold():
    rule = ExactRule()
    f = jnp.array([99.0, 100.0, 101.0])
    np.testing.assert_array_equal(np.asarray(rule.formation(f, 100.0)), [0.0, 0.0, 1.0])
    s = jnp.array([9.0, 10.0])
    np.testing.assert_array_equal(np.asarray(rule.survival(s, s * 0, 10.0, 5.0)), [1.0, 0.0])


def test_params_default_table1():
    p = Params()
    assert p.youngs_modulus == 1e6 and p.friction == 0.5 and p.stiffness_ratio == 0.5
