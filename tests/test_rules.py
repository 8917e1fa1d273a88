"""Exact versus smooth bond rules: per-contact convergence, load histories, time-step
independence, continuity in the parameters, and gradients of a short bonded flow.

The smooth rule (snowjax/rules/smooth.py) is s((1 - x)/w) for survival at load ratio
x = sigma/sigma_b (times the same factor in tau) and s((x - 1)/w) for formation at x = F_c/F_a,
with s the logistic function. Its error against the indicator at fixed x is
s(-|1 - x|/w) = exp(-|1 - x|/w) / (1 + exp(-|1 - x|/w)), i.e. between exp(-|1-x|/w)/2 and
exp(-|1-x|/w); over a uniform range of x the L1 error is 2 w ln 2 (exactly, up to the
exponentially small tails): linear in w.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.forces import BOND_FLOOR, pair_interactions
from snowjax.params import Config, Params, cohesion_from_eta, reference_stress
from snowjax.rules import ExactRule, SmoothRule
from snowjax.setup import bond_all_contacts
from snowjax.space import strip
from snowjax.step import simulator
from snowjax.system import make_system

from .helpers import config64, free_params, two_disk_pair, zero_history

F64 = jnp.float64
WIDTHS = (0.08, 0.04, 0.02, 0.01)
LN2 = math.log(2.0)


# --- per contact: pointwise and L1 convergence of the rule functions -----------------------

@pytest.mark.parametrize("x", [0.7, 0.9, 0.95, 1.05, 1.1, 1.3])
def test_pointwise_error_decays_as_exp_of_distance_over_width(x):
    """At fixed load ratio x != 1 the error is exp(-|1 - x|/w) up to a factor in [1/2, 1]."""
    exact, errs_s, errs_f = ExactRule(), [], []
    one = jnp.asarray(1.0, F64)
    for w in WIDTHS:
        smooth = SmoothRule(w)
        xs = jnp.asarray(x, F64)
        es = abs(float(smooth.survival(xs, 0.0 * xs, one, one)
                       - exact.survival(xs, 0.0 * xs, one, one)))
        ef = abs(float(smooth.formation(xs, one) - exact.formation(xs, one)))
        pred = math.exp(-abs(1.0 - x) / w)
        # survival carries the tau factor s(1/w): its own error exp(-1/w) is added
        assert 0.5 * pred <= es <= pred + math.exp(-1.0 / w) + 1e-300, (w, es, pred)
        assert 0.5 * pred <= ef <= pred, (w, ef, pred)
        errs_s.append(es)
        errs_f.append(ef)
    # rate: the error is exactly the logistic tail s(-z), z = |1 - x|/w, so
    # w log(1/err - 1) = |1 - x| for every width (the exponent, not just the trend)
    for w, ef, es in zip(WIDTHS, errs_f, errs_s, strict=True):
        assert w * math.log(1.0 / ef - 1.0) == pytest.approx(abs(1.0 - x), rel=1e-3)
        if x > 1:  # survival = s(-z) s(1/w) beyond the strength
            tau_factor = 1.0 / (1.0 + math.exp(-1.0 / w))
            assert w * math.log(tau_factor / es - 1.0) == pytest.approx(x - 1.0, rel=1e-3)
    # and from the widest to the narrowest width it falls as predicted
    drop = 2.0 * math.exp(-abs(1.0 - x) * (1.0 / WIDTHS[-1] - 1.0 / WIDTHS[0]))
    assert errs_f[-1] < drop * errs_f[0] and errs_s[-1] < drop * errs_s[0]


def test_l1_error_over_a_uniform_ratio_range_is_linear_in_width():
    x = jnp.linspace(0.0, 2.0, 400_001, dtype=F64)
    dx = float(x[1] - x[0])
    one = jnp.asarray(1.0, F64)
    l1_s, l1_f = [], []
    for w in WIDTHS:
        s, e = SmoothRule(w), ExactRule()
        l1_s.append(float(jnp.sum(jnp.abs(s.survival(x, 0 * x, one, one)
                                          - e.survival(x, 0 * x, one, one)))) * dx)
        l1_f.append(float(jnp.sum(jnp.abs(s.formation(x, one) - e.formation(x, one)))) * dx)
    for l1 in (l1_s, l1_f):
        l1 = np.array(l1)
        np.testing.assert_allclose(l1 / np.array(WIDTHS), 2 * LN2, rtol=2e-3)
        np.testing.assert_allclose(l1[:-1] / l1[1:], 2.0, rtol=3e-3)


def test_smooth_rule_is_bounded_monotone_and_exact_at_zero_width_limit_points():
    x = jnp.linspace(0.0, 3.0, 301, dtype=F64)
    one = jnp.asarray(1.0, F64)
    s = SmoothRule(0.05)
    surv = np.asarray(s.survival(x, 0.3 * x, one, one))
    form = np.asarray(s.formation(x, one))
    assert np.all((surv >= 0) & (surv <= 1)) and np.all((form >= 0) & (form <= 1))
    assert np.all(np.diff(surv) <= 0) and np.all(np.diff(form) >= 0)
    # the tau factor acts like the sigma one: tau at its strength halves survival
    assert float(s.survival(0.0 * one, one, one, one)) == pytest.approx(0.5, abs=1e-8)


# --- per contact: a kinematic loading history through the full pair law -------------------

R = 0.04
U = 0.05  # m/s, relative approach / separation speed
SIGMA_B = 5.0e3  # Pa
F_A = 200.0  # N
HIST_CFG = config64(dt=1e-5)


def _kin_params():
    return free_params(bond_force=F_A, bond_strength=SIGMA_B, damping_normal=0.0,
                       damping_shear=0.0)


@functools.partial(jax.jit, static_argnums=0)
def _kinematic_scan(cfg, rule, gaps, speeds, history, params):
    """Disk 1 at x = 0.5, disk 0 at 0.5 + 2R + gap(t), approaching at speed(t) (> 0: closing).

    Positions and velocities are prescribed (kinematic loading); the pair law advances the
    contact and bond history. Returns the bond state and the bond stress after every step."""
    system, cfg = two_disk_pair(R, R, cfg=cfg)
    disp = strip(cfg.length).displacement
    pairs = jnp.array([[0], [1]])

    def body(h, gs):
        gap, speed = gs
        pos = jnp.stack([jnp.stack([0.5 + 2 * R + gap, 0.5]), jnp.array([0.5, 0.5], F64)])
        vel = jnp.stack([jnp.stack([-speed, 0.0]), jnp.zeros(2, F64)])
        res = pair_interactions(pos, vel, jnp.zeros(2, F64), h, pairs, system, params, cfg,
                                rule, disp)
        return res.history, (res.history.bond[0], res.sigma[0], res.normal_force[0])

    _, out = jax.lax.scan(body, history, (gaps, speeds))
    return out


def _press_then_pull(dt, n_press_disp=4e-4, n_pull_disp=1.0e-3):
    """Overlap grows from 0 to 4e-4 m (F_c from 0 to 2 F_a), then the disks separate by
    1e-3 m, through zero bond load and past the bond's breaking point."""
    step = U * dt
    n1 = int(round(n_press_disp / step))
    n2 = int(round(n_pull_disp / step))
    gap1 = -step * np.arange(1, n1 + 1)
    gap2 = gap1[-1] + step * np.arange(1, n2 + 1)
    gaps = np.concatenate([gap1, gap2])
    speeds = np.concatenate([np.full(n1, U), np.full(n2, -U)])
    return jnp.asarray(gaps, F64), jnp.asarray(speeds, F64)


def test_bond_state_over_a_press_and_pull_history_converges_linearly_in_width():
    gaps, speeds = _press_then_pull(HIST_CFG.dt)
    p = _kin_params()
    out = _kinematic_scan(HIST_CFG, ExactRule(), gaps, speeds, zero_history(), p)
    b_exact, sig_exact, fn = (np.asarray(a) for a in out)
    # the exact history: formed at F_c > F_a, unloaded at the formation overlap, broken at
    # sigma_b: it crosses both thresholds
    assert b_exact.max() == 1.0 and b_exact[-1] == 0.0 and b_exact[0] == 0.0
    k_n = 1.0e6  # N/m for E = 1e6 Pa, equal radii
    i_form = int(np.argmax(b_exact > 0))
    assert fn[i_form] > F_A >= fn[i_form - 1]
    i_break = int(np.argmax((np.arange(b_exact.size) > i_form) & (b_exact == 0)))
    assert sig_exact[i_break] >= SIGMA_B > sig_exact[i_break - 1]
    step = U * HIST_CFG.dt
    # Predicted L1 error in displacement units, each transition measured in the variable that
    # its ratio is linear in (overlap for formation, beam extension for breakage), with
    # d_a = F_a / k_n and d_b = sigma_b A_b / (k_b A_b):
    # - formation: the logistic against the step, 2 w ln2 d_a;
    # - breakage: the stored load is carried from the first step the state exceeds
    #   BOND_FLOOR, at F_c / F_a = 1 - w ln((1 - floor) / floor), so the beam holds
    #   D = w ln((1 - floor) / floor) d_a more compression than the exact bond and breaks D
    #   later; a logistic of scale c = w d_b shifted by D differs from the step by
    #   D + 2 c ln(1 + exp(-D / c)).
    d_a = F_A / k_n
    d_b = SIGMA_B * 2 * R / 1.0e6
    floor_logit = math.log((1.0 - BOND_FLOOR) / BOND_FLOOR)
    errs = []
    for w in WIDTHS:
        b = np.asarray(_kinematic_scan(HIST_CFG, SmoothRule(w), gaps, speeds, zero_history(), p)[0])
        assert np.all((b >= 0) & (b <= 1))
        err = np.sum(np.abs(b - b_exact)) * step
        errs.append(err)
        shift, c = w * floor_logit * d_a, w * d_b
        predicted = 2 * w * LN2 * d_a + shift + 2 * c * math.log1p(math.exp(-shift / c))
        np.testing.assert_allclose(err, predicted, rtol=0.1 if w < 0.05 else 0.15)
        # away from the thresholds (more than 8 widths) the states agree to exp(-8)
        far = (np.abs(fn / F_A - 1) > 8 * w) | (fn <= 0)
        far &= np.abs((np.arange(b.size) - i_break) * step - shift) > 8 * w * d_b
        assert np.max(np.abs(b - b_exact)[far]) < 2 * math.exp(-8)
    errs = np.array(errs)
    np.testing.assert_allclose(errs[:-1] / errs[1:], 2.0, rtol=0.12)


def _triangle(dt, turns):
    """Gap (> 0: apart) going linearly through ``turns`` [m] at speed U, sampled every dt.

    Every turning point is on the grid of dt and of dt/2, so both samplings see the same peaks."""
    step = U * dt
    gaps, speeds = [], []
    g = turns[0]
    for a, b in zip(turns[:-1], turns[1:], strict=True):
        n = int(round(abs(b - a) / step))
        sgn = 1.0 if b > a else -1.0
        gaps.extend(g + sgn * step * np.arange(1, n + 1))
        speeds.extend([-sgn * U] * n)
        g = gaps[-1]
    return jnp.asarray(gaps, F64), jnp.asarray(speeds, F64)


def _at_common_times(series_dt, series_half):
    return np.asarray(series_dt), np.asarray(series_half)[1::2]


def test_bond_state_does_not_depend_on_the_time_step_at_equal_load():
    """A pre-formed bond pulled up and down (breakage) and a contact pressed up and down
    (formation), each sampled with dt and dt/2: the smooth bond state at equal load is the
    same, and it is the rule applied to the running extreme of the load (0 at or below
    BOND_FLOOR)."""
    p = _kin_params()
    w = 0.05
    rule = SmoothRule(w)
    d_b = SIGMA_B * 2 * R / 1.0e6  # beam extension at sigma = sigma_b
    d_a = F_A / 1.0e6  # overlap at F_c = F_a
    cases = {
        # bonded, apart by 1 nm so the contact is open: tensile loading 0.9, 0.3, 1.0, 0.5, 1.08
        "breakage": ([1e-9 + f * d_b for f in (0.0, 0.9, 0.3, 1.0, 0.5, 1.08)],
                     zero_history(bond=1.0)),
        # pressed: F_c / F_a = 0.9, 0.4, 1.02, 0.6, 1.1
        "formation": ([-f * d_a for f in (0.0, 0.9, 0.4, 1.02, 0.6, 1.1)], zero_history()),
    }
    for name, (turns, h0) in cases.items():
        out = {}
        for dt in (1e-5, 5e-6):
            gaps, speeds = _triangle(dt, turns)
            out[dt] = (np.asarray(gaps), *(np.asarray(a) for a in _kinematic_scan(
                HIST_CFG.replace(dt=dt), rule, gaps, speeds, h0, p)))
        g1, b1, s1, f1 = out[1e-5]
        g2, b2, s2, f2 = out[5e-6]
        np.testing.assert_allclose(g2[1::2], g1, atol=1e-15)
        np.testing.assert_allclose(b2[1::2], b1, rtol=1e-10, atol=1e-13)
        if name == "breakage":
            np.testing.assert_allclose(s2[1::2], s1, rtol=1e-9)
            expected = np.asarray(rule.survival(jnp.maximum.accumulate(jnp.asarray(s1)),
                                                0.0 * s1, SIGMA_B, 0.5 * SIGMA_B))
        else:
            np.testing.assert_allclose(f2[1::2], f1, rtol=1e-9)
            expected = np.asarray(rule.formation(jnp.maximum.accumulate(jnp.asarray(f1)), F_A))
        expected = np.where(expected > BOND_FLOOR, expected, 0.0)  # states <= floor are broken
        np.testing.assert_allclose(b1, expected, rtol=1e-10, atol=1e-13)
        # the history crossed the threshold: the state ends far from where it started
        assert (b1[-1] < 0.3) if name == "breakage" else (b1[-1] > 0.7)
        # a per-step multiplicative rule b *= survival would depend on dt: the test can tell
        if name == "breakage":
            surv1 = np.asarray(rule.survival(jnp.asarray(s1), 0 * s1, SIGMA_B, 0.5 * SIGMA_B))
            surv2 = np.asarray(rule.survival(jnp.asarray(s2), 0 * s2, SIGMA_B, 0.5 * SIGMA_B))
            mult1, mult2 = np.cumprod(surv1), np.cumprod(surv2)[1::2]
            assert np.max(np.abs(mult1 - mult2)) > 1e-2


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_smooth_bond_pulled_far_past_its_strength_ends_exactly_broken(dtype):
    """The logistic tail never reaches 0 in floating point (sigmoid(-70) = 4e-31 in fp32); a
    remnant like that used to stay as the bond state of a separated pair with zeroed beam loads
    (so it could never decay further) and trip the lost-bond check at the next rebuild. States
    at or below BOND_FLOOR are broken: the state reaches exactly 0 and stays there."""
    p = _kin_params()
    rule = SmoothRule(0.05)
    d_b = SIGMA_B * 2 * R / 1.0e6  # beam extension at sigma = sigma_b
    gaps, speeds = _triangle(1e-5, [1e-9, 1e-9 + 6.0 * d_b])  # to 6 sigma_b in tension
    b, sigma, _ = (np.asarray(a) for a in _kinematic_scan(HIST_CFG, rule, gaps, speeds,
                                                          zero_history(bond=1.0), p))
    if dtype == "float32":  # the same survival values in fp32, as the fp32 simulator sees them
        surv = np.asarray(rule.survival(jnp.asarray(sigma, jnp.float32), jnp.float32(0.0),
                                        jnp.float32(SIGMA_B), jnp.float32(0.5 * SIGMA_B)))
        assert 0.0 < surv.min() < BOND_FLOOR  # the tail is still positive where it ends
    assert b[-1] == 0.0
    first = int(np.argmax(b == 0.0))
    assert np.all(b[first:] == 0.0) and b[first - 1] > BOND_FLOOR
    assert sigma[first] / SIGMA_B > 1.0 + 13.0 * 0.05  # the floor is crossed 13 widths out


def test_contact_force_is_continuous_in_bond_strength_with_the_smooth_rule():
    """A bond under a tensile load sigma_0: the force it transmits against sigma_b around
    sigma_0 is smooth with the smooth rule (increments shrink with the sampling step, grad
    matches the analytic derivative) and jumps by the whole bond force with the exact rule."""
    system, cfg = two_disk_pair(R, R, cfg=HIST_CFG)
    sigma0 = 4.0e3
    area = 2 * R
    hist = zero_history(bond=1.0)._replace(bond_normal=jnp.full((1,), -sigma0 * area, F64))
    pos = [[0.5 + 2 * R + 1e-6, 0.5], [0.5, 0.5]]
    w = 0.05

    def force(sb, rule):
        p = free_params()._replace(bond_strength=sb)
        res = pair_interactions(jnp.asarray(pos, F64), jnp.zeros((2, 2), F64),
                                jnp.zeros(2, F64), hist, jnp.array([[0], [1]]), system, p,
                                cfg, rule, strip(cfg.length).displacement)
        return res.force[0, 0]

    # a sweep of sigma_b through sigma_0 at three sampling steps h [Pa]
    forces = jax.jit(jax.vmap(force, in_axes=(0, None)))
    jumps = {}
    for rule in (SmoothRule(w), ExactRule()):
        for h in (20.0, 10.0, 5.0):
            sbs = jnp.asarray(sigma0 + np.arange(-200.0, 200.0 + h, h), F64)
            f = np.asarray(forces(sbs, rule))
            jumps[(type(rule).__name__, h)] = np.max(np.abs(np.diff(f)))
    full = sigma0 * area  # N, the bond force
    for h in (20.0, 10.0, 5.0):
        assert jumps[("ExactRule", h)] == pytest.approx(full, rel=1e-9)
    js = [jumps[("SmoothRule", h)] for h in (20.0, 10.0, 5.0)]
    assert js[0] < 0.1 * full
    np.testing.assert_allclose([js[0] / js[1], js[1] / js[2]], 2.0, rtol=0.05)

    # derivative: F = -s(x) sigma0 A with x = (1 - sigma0/sigma_b)/w, F along +x on disk 0
    grad = jax.jit(jax.grad(force), static_argnums=1)
    for sb in (3.9e3, 4.0e3, 4.2e3):
        g = float(grad(jnp.asarray(sb, F64), SmoothRule(w)))
        xx = (1 - sigma0 / sb) / w
        sg = 1 / (1 + math.exp(-xx))
        analytic = -sg * (1 - sg) * (sigma0 / sb**2) / w * sigma0 * area
        # the tau factor s(1/w) multiplies both
        analytic *= 1 / (1 + math.exp(-1 / w))
        assert math.isfinite(g) and g == pytest.approx(analytic, rel=1e-6)


# --- gradients of a short bonded flow -----------------------------------------------------

GRAD_STEPS = 100


def _lattice_flow():
    """A prepared bonded block: 8 rows x 12 polydisperse disks on a triangular lattice above
    the ground row, all touching pairs bonded, sliding downslope at 1 m/s (fp64)."""
    cfg = Config(length=0.96, height=0.6, dtype="float64", dt=1e-4, dp_mode=0)
    rng = np.random.default_rng(4)
    nx, ny = 12, 8
    sp = 0.0795
    rows = []
    for k in range(ny):
        y = 0.0689 * (k + 1)
        x = (np.arange(nx) + 0.5 * ((k + 1) % 2)) * cfg.length / nx
        rows.append(np.stack([x, np.full(nx, y)], -1))
    pos = np.concatenate(rows)
    del sp
    radii = rng.uniform(0.0385, 0.0415, pos.shape[0])
    ground = np.stack([(np.arange(cfg.n_ground) + 0.5) * 2 * cfg.ground_radius,
                       np.zeros(cfg.n_ground)], -1)
    position = np.concatenate([pos, ground])
    radius = np.concatenate([radii, np.full(cfg.n_ground, cfg.ground_radius)])
    mobile = np.arange(radius.size) < pos.shape[0]
    system = make_system(radius, mobile, cfg)
    vel = np.zeros_like(position)
    vel[mobile, 0] = 1.0
    return cfg, system, position, vel


def _bonded_flow(width, steps):
    """jit(observe): theta = (eta_a, eta_f, mu_g) -> ([mean downslope velocity, bond count]
    after ``steps`` steps of the bonded block, error), and the initial bond count."""
    cfg, system, position, vel = _lattice_flow()
    sim = simulator(system, cfg, SmoothRule(width))
    st = sim.init_fn(position, vel)
    st = bond_all_contacts(st, system, cfg.length)
    mass = float(jnp.sum(jnp.where(system.mobile, system.mass, 0.0)))
    sigma_ref = reference_stress(mass, cfg)

    def observe(theta):
        eta_a, eta_f, mu_g = theta[0], theta[1], theta[2]
        f_a, sigma_b = cohesion_from_eta(eta_a, eta_f, sigma_ref, cfg.r_mean)
        p = Params().astype(F64)._replace(bond_force=f_a, bond_strength=sigma_b,
                                          ground_friction=mu_g)
        body = jax.checkpoint(lambda s, _: (sim.step_fn(s, p), None))
        s, _ = jax.lax.scan(body, st, None, length=steps)
        m = jnp.where(system.mobile, system.mass, 0.0)
        vmean = jnp.sum(m * s.velocity[:, 0]) / jnp.sum(m)
        n = s.position.shape[0]
        bonds = jnp.sum(jnp.where(s.pairs[0] < n, s.pair_history.bond, 0.0))
        return jnp.stack([vmean, bonds]), s.error

    return jax.jit(observe), float(jnp.sum(jnp.where(st.pairs[0] < st.position.shape[0],
                                                    st.pair_history.bond, 0.0)))


def _central_differences(f, theta, rel):
    """[outputs, 3] central differences of f (a 1-D array function) with relative steps."""
    cols = []
    for k in range(theta.size):
        h = rel * float(theta[k])
        e = jnp.zeros(theta.size, F64).at[k].set(h)
        cols.append((np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h))
    return np.stack(cols, -1)


@pytest.fixture(scope="module")
def bonded_flow():
    return _bonded_flow(0.2, GRAD_STEPS)


def test_gradients_wrt_eta_a_eta_f_mu_g_match_central_differences(bonded_flow):
    observe, bonds0 = bonded_flow
    theta = jnp.asarray([1.0, 1.0, 0.5], F64)
    (obs, err) = observe(theta)
    assert int(err) == 0
    assert bonds0 > 150
    jac = np.asarray(jax.jit(jax.jacrev(lambda t: observe(t)[0]))(theta))  # [2 obs, 3 params]
    assert np.all(np.isfinite(jac))
    fd = _central_differences(lambda t: observe(t)[0], theta, 1e-5)
    # physics: ground friction slows the block at ~ g cos(theta) per unit mu_g (0.01 s: 0.09
    # m/s); aggregation (larger eta_a, smaller F_a) makes more bond state; eta_f changes it
    assert -0.15 < jac[0, 2] < -0.05
    assert jac[1, 0] > 1.0 and abs(jac[1, 1]) > 0.05
    np.testing.assert_allclose(jac, fd, rtol=1e-3, atol=1e-6 * np.abs(jac).max())


def test_gradients_through_1000_steps_of_breaking_and_forming_bonds_match_differences():
    """The smooth rule at w = 0.05 over 1000 steps (0.1 s) of the sliding bonded block, with
    bonds breaking and forming throughout: jax.grad of the mean velocity equals the central
    difference in each of eta_a, eta_f and mu_g. (With the former kept / new rescaling of the
    stored beam load, the gradient here was 1e86 against differences of order 1.)"""
    observe, bonds0 = _bonded_flow(0.05, 1000)
    theta = jnp.asarray([1.0, 1.0, 0.5], F64)
    obs, err = observe(theta)
    assert int(err) == 0
    assert abs(float(obs[1]) - bonds0) > 10.0  # bonds did break or form: the rule is exercised
    grad = np.asarray(jax.jit(jax.grad(lambda t: observe(t)[0][0]))(theta))
    assert np.all(np.isfinite(grad)) and grad[2] < 0.0  # ground friction slows the block
    fd = _central_differences(lambda t: observe(t)[0][:1], theta, 1e-6)[0]
    np.testing.assert_allclose(grad, fd, rtol=1e-3)
