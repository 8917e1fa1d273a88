"""Contact laws against analytic facts: restitution, Coulomb slip, bond strength, formation."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.params import Params
from snowjax.rules import ExactRule

from .helpers import (
    config64,
    free_params,
    make_sim,
    pair_step,
    run_steps,
    two_disk_pair,
    zero_history,
)


def collide(beta, dt, dp_mode=2, v0=1.0, r=0.04, duration=0.02, full=False):
    cfg = config64(dt=dt, dp_mode=dp_mode)
    system, sim = make_sim([r, r], [True, True], cfg)
    pos = np.array([[1.0, 1.0], [1.0 + 2 * r + 1e-4, 1.0]])
    vel = np.array([[v0, 0.0], [-v0, 0.0]])
    state = sim.init_fn(pos, vel)
    p = free_params(damping_normal=beta, damping_shear=beta)
    # the collision lasts pi / omega_d ~ 3 ms; run 20 ms
    state = run_steps(sim, state, p, int(round(duration / dt)))
    v = np.asarray(state.velocity)
    assert int(state.error) == 0
    return (v[1, 0] - v[0, 0]) / (2 * v0)


def e_no_tension(beta):
    """Restitution of a linear spring-dashpot contact whose total normal force may not pull
    (dp_mode 1). The overlap x(t) = v0/w_d e^(-b w0 t) sin(w_d t) (w_d = w0 sqrt(1 - b^2))
    holds until the force k x + c x' = -m x'' reaches 0, at w_d t* = pi - atan2(2 b sqrt(1 -
    b^2), 1 - 2 b^2); the disks leave with |x'(t*)|, so e = e^(-b w0 t*) |cos(w_d t*) - b /
    sqrt(1 - b^2) sin(w_d t*)| (Schwager and Poeschel 2007)."""
    root = math.sqrt(1.0 - beta**2)
    phase = math.pi - math.atan2(2.0 * beta * root, 1.0 - 2.0 * beta**2)
    a = beta / root
    return math.exp(-a * phase) * abs(math.cos(phase) - a * math.sin(phase))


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


def test_no_tension_formula_limits():
    # b -> 0: elastic; b = 1/sqrt(2): the force vanishes at w_d t* = pi / 2
    assert e_no_tension(0.0) == pytest.approx(1.0, abs=1e-15)
    b = 1.0 / math.sqrt(2.0)
    assert e_no_tension(b) == pytest.approx(math.exp(-math.pi / 2) * 1.0, rel=1e-12)


@pytest.mark.parametrize("beta", [0.3, 0.8])  # both sides of beta = 1/sqrt(2)
def test_no_tension_dashpot_mode_matches_its_analytic_restitution(beta):
    # dp_mode 1 forbids a tensile total normal force: the disks separate when k x + c x' = 0,
    # before the overlap closes, and leave faster than with the full dashpot. Measured relative
    # error 7e-4 (beta 0.3) and 2.3e-3 (beta 0.8) at dt = 2e-6 s (first order in dt).
    e1 = collide(beta, 2e-6, dp_mode=1, duration=0.01)
    assert e1 == pytest.approx(e_no_tension(beta), rel=3e-3)
    # ... and it is not the full dashpot's value (0.372 and 0.015 here)
    assert abs(e1 - math.exp(-beta * math.pi / math.sqrt(1 - beta**2))) > 0.05


def test_two_body_collision_conserves_momentum_and_takes_the_right_energy():
    """Unequal disks (r 0.04 and 0.03 m) meeting at 1.5 and -0.5 m/s: the total momentum is
    kept to round-off, the centre-of-mass energy leaves with the factor e^2 and the rest
    (M V_cm^2 / 2) is untouched; nothing spins or moves sideways. beta = 0: e = 1."""
    r_i, r_j, v_i, v_j = 0.04, 0.03, 1.5, -0.5
    for beta, rel in ((0.0, 1e-3), (0.5, 2e-3)):
        cfg = config64(dt=2e-6)
        system, sim = make_sim([r_i, r_j], [True, True], cfg)
        pos = np.array([[1.0, 1.0], [1.0 + r_i + r_j + 1e-4, 1.0]])
        state = sim.init_fn(pos, np.array([[v_i, 0.0], [v_j, 0.0]]))
        p = free_params(damping_normal=beta, damping_shear=beta)
        end = run_steps(sim, state, p, 5000)  # 10 ms; the contact lasts ~3 ms
        assert int(end.error) == 0
        m_i, m_j = 500.0 * math.pi * r_i**2, 500.0 * math.pi * r_j**2  # rho pi r^2, 1 m deep
        v = np.asarray(end.velocity)
        p0 = m_i * v_i + m_j * v_j
        assert m_i * v[0, 0] + m_j * v[1, 0] == pytest.approx(p0, abs=1e-13 * m_i)
        np.testing.assert_array_equal(v[:, 1], 0.0)
        np.testing.assert_array_equal(np.asarray(end.angular_velocity), 0.0)
        assert v[1, 0] > v[0, 0]  # separating
        mu, big_m = m_i * m_j / (m_i + m_j), m_i + m_j
        e = math.exp(-beta * math.pi / math.sqrt(1 - beta**2))
        ke_cm = 0.5 * p0**2 / big_m
        ke_rel = 0.5 * mu * (v_i - v_j) ** 2
        ke = 0.5 * m_i * v[0, 0] ** 2 + 0.5 * m_j * v[1, 0] ** 2
        assert ke - ke_cm == pytest.approx(e**2 * ke_rel, rel=2 * rel)
        assert (v[1, 0] - v[0, 0]) / (v_i - v_j) == pytest.approx(e, rel=rel)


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


# The 2D parallel bond (PFC), written out here independently of snowjax.contact.bond_geometry:
# R_b = min(r_i, r_j), A_b = 2 R_b (1 m deep), I_b = (2/3) R_b^3, kb_n = E_b / (r_i + r_j),
# kb_s = kb_n / kappa; per step Fb_n -= kb_n A_b v_n dt, Fb_s -= kb_s A_b v_t dt,
# M_b -= kb_n I_b (w_i - w_j) dt; sigma = -Fb_n / A_b + |M_b| R_b / I_b, tau = |Fb_s| / A_b.
E_B, KAPPA = 1.0e6, 0.5  # the defaults (Params.bond_youngs_modulus, Params.stiffness_ratio)


@pytest.mark.parametrize("mode", ["tension", "shear", "bending"])
def test_bond_breaks_exactly_when_stress_reaches_strength(mode):
    system, cfg = two_disk_pair()
    sigma_b = 1.0e3
    p = free_params(bond_strength=sigma_b, bond_force=1e12, damping_normal=0.0,
                    damping_shear=0.0)
    assert float(p.bond_youngs_modulus) == E_B and float(p.stiffness_ratio) == KAPPA
    r_b = 0.04
    kb_n = E_B / (0.04 + 0.04)
    u = 2.1e-3  # strength / per-step load is not an integer: no rounding tie
    if mode == "tension":
        # j moves away from i along +x: n = -x (from j to i), v_n = v_rel . n > 0 (opening)
        vel, omega = np.array([[0.0, 0.0], [u, 0.0]]), np.zeros(2)
        per_step = kb_n * u * cfg.dt  # kb_n A_b u dt / A_b
        strength = sigma_b
        col = 0
    elif mode == "shear":
        vel, omega = np.array([[0.0, 0.0], [0.0, u]]), np.zeros(2)
        per_step = kb_n / KAPPA * u * cfg.dt
        strength = 0.5 * sigma_b
        col = 1
    else:
        w = 0.05
        vel, omega = np.zeros((2, 2)), np.array([w, -w])
        per_step = kb_n * 2 * w * cfg.dt * r_b  # |M_b| R_b / I_b: I_b cancels here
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


@pytest.mark.parametrize("mode", ["tension", "shear", "bending"])
def test_bond_loads_forces_and_moment_follow_the_parallel_bond_geometry(mode):
    """Unequal disks (r_i 0.03 m, r_j 0.045 m; R_b = r_i) 1 um apart, bonded, driven at fixed
    geometry for 10 steps: the stored loads, the force and torques on both disks and the
    stresses are the hard-coded parallel-bond values (bond_moment checks I_b, which the bending
    stress alone does not see)."""
    r_i, r_j, gap, steps = 0.03, 0.045, 1e-6, 10
    system, cfg = two_disk_pair(r_i=r_i, r_j=r_j)
    dt = cfg.dt
    p = free_params(damping_normal=0.0, damping_shear=0.0)  # strengths 1e12: never breaks
    r_b = min(r_i, r_j)
    a_b, i_b = 2.0 * r_b, (2.0 / 3.0) * r_b**3
    kb_n = E_B / (r_i + r_j)
    kb_s = kb_n / KAPPA
    arm_i, arm_j = r_i + gap / 2, r_j + gap / 2  # the contact point is mid-gap
    d = r_i + r_j + gap
    pos = np.array([[1.0, 1.0], [1.0 + d, 1.0]])  # n = (x_i - x_j) / d = -x, t = (0, -1)
    u, w = 2.0e-3, 0.05
    vel, omega = np.zeros((2, 2)), np.zeros(2)
    fb_n = fb_s = m_b = 0.0
    if mode == "tension":
        vel[1, 0] = u  # v_n = u (opening)
        fb_n = -kb_n * a_b * u * dt * steps
    elif mode == "shear":
        vel[1, 1] = u  # v_rel = (0, -u): v_t = u
        fb_s = -kb_s * a_b * u * dt * steps
    else:
        omega[:] = w, -w * arm_i / arm_j  # no sliding at the contact point: v_t = 0
        m_b = -kb_n * i_b * (omega[0] - omega[1]) * dt * steps
    h = zero_history(bond=1.0)
    for _ in range(steps):
        res = pair_step(system, cfg, p, pos, vel, omega, h)
        h = res.history
    assert float(h.bond[0]) == 1.0
    rel = dict(rel=1e-12, abs=1e-12 * max(abs(fb_n), abs(fb_s), abs(m_b) / r_b))
    assert float(h.bond_normal[0]) == pytest.approx(fb_n, **rel)
    assert float(h.bond_shear[0]) == pytest.approx(fb_s, **rel)
    assert float(h.bond_moment[0]) == pytest.approx(m_b, **rel)
    # force on i = Fb_n n + Fb_s t, with n = (-1, 0), t = (0, -1); torques -a Fb_s +- M_b
    f = np.asarray(res.force[0])
    assert f[0] == pytest.approx(-fb_n, **rel) and f[1] == pytest.approx(-fb_s, **rel)
    assert float(res.torque_i[0]) == pytest.approx(-arm_i * fb_s + m_b, **rel)
    assert float(res.torque_j[0]) == pytest.approx(-arm_j * fb_s - m_b, **rel)
    sigma = -fb_n / a_b + abs(m_b) * r_b / i_b
    tau = abs(fb_s) / a_b
    assert float(res.sigma[0]) == pytest.approx(sigma, rel=1e-12, abs=1e-9)
    assert float(res.tau[0]) == pytest.approx(tau, rel=1e-12, abs=1e-9)
    assert max(sigma, tau) > 1.0  # loaded: ~10 Pa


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
    # the next step loads it by kb_n A_b v dt, kb_n = E_b / (r_i + r_j), A_b = 2 min(r_i, r_j)
    res2 = pair_step(system, cfg, p, pos, vel, np.zeros(2), res.history)
    k_bond = E_B / (2 * r) * (2 * r)
    assert float(res2.history.bond_normal[0]) == pytest.approx(k_bond * 0.1 * cfg.dt, rel=1e-12)


def test_exact_rule_is_strict_at_formation_threshold():
    rule = ExactRule()
    f = jnp.array([99.0, 100.0, 101.0])
    np.testing.assert_array_equal(np.asarray(rule.formation(f, 100.0)), [0.0, 0.0, 1.0])
    s = jnp.array([9.0, 10.0])
    np.testing.assert_array_equal(np.asarray(rule.survival(s, s * 0, 10.0, 5.0)), [1.0, 0.0])


def test_params_default_table1():
    p = Params()
    assert p.youngs_modulus == 1e6 and p.friction == 0.5 and p.stiffness_ratio == 0.5
