"""The paper's unstated choices as Config options (docs/MODEL.md §4): each option's defining
behaviour on one pair of disks, and the defaults unchanged."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.contact import bond_geometry
from snowjax.forces import pair_interactions
from snowjax.params import ParameterError
from snowjax.rules import ExactRule, SmoothRule
from snowjax.space import strip
from snowjax.state import ContactHistory

from .helpers import config64, free_params, two_disk_pair

F64 = jnp.float64
R = 0.04
F_A = 200.0  # N
SIGMA_B = 5.0e3  # Pa


@functools.partial(jax.jit, static_argnums=(0, 1))
def _pair(cfg, rule, overlap, v_close, history, params, step):
    """One pair-law evaluation for disks 0 (at 0.5 + 2R - overlap) and 1 (at 0.5), disk 0
    moving towards disk 1 at ``v_close`` [m/s]."""
    system, cfg = two_disk_pair(R, R, cfg=cfg)
    pos = jnp.stack([jnp.stack([0.5 + 2 * R - overlap, 0.5]), jnp.array([0.5, 0.5], F64)])
    vel = jnp.stack([jnp.stack([-v_close, 0.0]), jnp.zeros(2, F64)])
    return pair_interactions(pos, vel, jnp.zeros(2, F64), history, jnp.array([[0], [1]]), system,
                             params, cfg, rule, strip(cfg.length).displacement, step=step)


def _history(bond=0.0, moment=0.0):
    h = ContactHistory.zeros(1, F64)
    return h._replace(bond=jnp.full((1,), bond, F64), bond_moment=jnp.full((1,), moment, F64))


def _params(**kw):
    return free_params(bond_force=F_A, bond_strength=SIGMA_B, damping_normal=0.0,
                       damping_shear=0.0, **kw)


# a compressed contact (k_n = 1e6 N/m: F_c = 400 N = 2 F_a) whose bond carries a moment that
# breaks it: sigma = |M| R / I = 3 |M| / (2 R^2) = 2 sigma_b for |M| = (4/3) R^2 sigma_b
OVERLAP = 4e-4
BREAKING_MOMENT = 4.0 / 3.0 * R**2 * SIGMA_B


@pytest.mark.parametrize("rule", [ExactRule(), SmoothRule(0.02)], ids=["exact", "smooth"])
def test_after_breakage_a_pair_never_re_forms_in_the_step_it_broke(rule):
    hist = _history(bond=1.0, moment=BREAKING_MOMENT)
    every = _pair(config64(), rule, OVERLAP, 0.0, hist, _params(), 0)
    after = _pair(config64(bond_formation="after-breakage"), rule, OVERLAP, 0.0, hist, _params(), 0)
    # today's reading: the bond breaks and re-forms at once, unloaded
    assert float(every.history.bond[0]) == pytest.approx(1.0, abs=1e-6)
    assert float(every.history.bond_moment[0]) == 0.0
    # after-breakage: broken now; the contact, still pressed, forms a new bond in the next step
    assert float(after.history.bond[0]) == pytest.approx(0.0, abs=1e-6)
    nxt = _pair(config64(bond_formation="after-breakage"), rule, OVERLAP, 0.0, after.history,
                _params(), 1)
    assert float(nxt.history.bond[0]) == pytest.approx(1.0, abs=1e-6)
    # a bond that survives is unaffected by the option
    intact = _history(bond=1.0, moment=0.1 * BREAKING_MOMENT)
    kept = _pair(config64(bond_formation="after-breakage"), rule, OVERLAP, 0.0, intact, _params(),
                 0)
    assert float(kept.history.bond[0]) == pytest.approx(1.0, abs=1e-6)


def test_formation_is_checked_only_every_n_steps():
    cfg = config64(formation_interval=4)
    bonds = [float(_pair(cfg, ExactRule(), OVERLAP, 0.0, _history(), _params(), k).history.bond[0])
             for k in range(9)]
    assert bonds == [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    every = [float(_pair(config64(), ExactRule(), OVERLAP, 0.0, _history(), _params(),
                         k).history.bond[0]) for k in range(3)]
    assert every == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("factor", [0.0, 0.5, 1.0])
def test_the_moment_contribution_factor_scales_the_bending_stress(factor):
    cfg = config64(bond_moment_factor=factor)
    moment = 0.3 * BREAKING_MOMENT  # sigma from bending alone: 0.6 sigma_b at factor 1
    res = _pair(cfg, ExactRule(), 0.0, 0.0, _history(bond=1.0, moment=moment), _params(), 0)
    inertia = 2.0 / 3.0 * R**3
    assert float(res.sigma[0]) == pytest.approx(factor * moment * R / inertia, rel=1e-12)
    # at factor 0 a moment far beyond the strength breaks nothing; at 1 it breaks the bond
    big = _history(bond=1.0, moment=3 * BREAKING_MOMENT)
    broken = float(_pair(cfg, ExactRule(), 0.0, 0.0, big, _params(), 0).history.bond[0]) == 0.0
    assert broken == (factor > 0.0)


def test_the_bonded_dashpot_can_include_the_bond_stiffness():
    """Normal dashpot force on an approaching bonded pair: -2 beta sqrt(m_c k) v_n, with
    k = k_n (PFC) or k_n + kb_n A_b; unbonded pairs are the same under both."""
    beta, v = 0.5, 0.2
    p = free_params(bond_force=1e12, bond_strength=1e12, damping_normal=beta, damping_shear=0.0)
    system, _ = two_disk_pair(R, R, cfg=config64())
    m_c = float(system.mass[0]) / 2.0
    k_n = 1.0e6
    k_b = float(bond_geometry(R, R, float(p.bond_youngs_modulus), float(p.stiffness_ratio)).k_n)
    spring = k_n * OVERLAP
    for mode, k_damp in (("linear", k_n), ("linear+bond", k_n + k_b)):
        cfg = config64(bonded_dashpot=mode)
        bonded = _pair(cfg, ExactRule(), OVERLAP, v, _history(bond=1.0), p, 0)
        assert float(bonded.normal_force[0]) == pytest.approx(
            spring + 2 * beta * math.sqrt(m_c * k_damp) * v, rel=1e-9)
        loose = _pair(cfg, ExactRule(), OVERLAP, v, _history(bond=0.0), p, 0)
        assert float(loose.normal_force[0]) == pytest.approx(
            spring + 2 * beta * math.sqrt(m_c * k_n) * v, rel=1e-9)


def test_the_defaults_are_todays_reading_and_bad_options_are_refused():
    cfg = config64()
    assert (cfg.bond_formation, cfg.formation_interval, cfg.bond_moment_factor,
            cfg.bonded_dashpot, cfg.time_step) == ("every-step", 1, 1.0, "linear", "fixed")
    for bad, match in ((dict(bond_formation="sometimes"), "bond_formation must be one of"),
                       (dict(formation_interval=0), "formation_interval must be an integer"),
                       (dict(bond_moment_factor=1.5), r"bond_moment_factor must be in \[0, 1\]"),
                       (dict(bonded_dashpot="bond"), "bonded_dashpot must be one of")):
        with pytest.raises(ParameterError, match=match):
            config64(**bad)


def test_pfc_auto_time_step_is_pfcs_rule_for_a_bonded_light_disk():
    """(e) PFC's automatic step written out for the defaults: the lightest disk (r 0.032 m,
    rho 500: m = 1.608 kg/m, I = m r^2 / 2) with four bonded contacts; translation k_t =
    4 (k_n + k_s + kb_n A_b + kb_s A_b) = 4 (1 + 2 + 1 + 2) MN/m (kappa = k_n / k_s = 0.5),
    rotation k_r = 4 ((k_s + kb_s A_b) r^2 + kb_n I_b), kb_n I_b = E_b / (2 r) 2 r^3 / 3; 0.8
    times the smaller sqrt(m / k) (here the rotation's). Above snowjax's conservative limit,
    so check_time_step accepts it only for time_step 'pfc-auto' and the same stiffnesses."""
    from snowjax.params import Config, Params
    from snowjax.stability import check_time_step, critical_time_step, pfc_time_step

    r = 0.032
    m = 500.0 * math.pi * r * r
    k_t = 4 * 6e6
    k_r = 4 * (4e6 * r * r + 1e6 / (2 * r) * 2 * r**3 / 3)
    want = 0.8 * min(math.sqrt(m / k_t), math.sqrt(0.5 * m * r * r / k_r))
    cfg = Config(time_step="pfc-auto")
    assert cfg.dt == pytest.approx(want, rel=1e-12) == pytest.approx(1.7232e-4, rel=1e-4)
    assert cfg.replace(length=0.96).dt == cfg.dt  # the set-up's size does not matter
    assert cfg.dt > critical_time_step(cfg) > Config().dt
    assert check_time_step(cfg) == cfg.dt
    with pytest.raises(ParameterError, match="above the stability limit"):
        check_time_step(Config(dt=cfg.dt))
    with pytest.raises(ParameterError, match="these parameters need"):
        check_time_step(cfg, Params(youngs_modulus=4e6))
    assert pfc_time_step(cfg, Params(youngs_modulus=4e6, bond_youngs_modulus=4e6)) == \
        pytest.approx(cfg.dt / 2, rel=1e-12)
    with pytest.raises(ParameterError, match="time_step must be one of"):
        Config(time_step="auto")


def test_the_measured_sigma_loop_converges_on_a_small_column():
    """(b) <sigma> as the paper defines it: the loop starts from the lithostatic estimate, each
    run uses the previous run's measured depth-averaged pressure, and it stops once they agree
    within 5 %. The column here is at rest on a level bed (scenario 3's eta, 0.96 m x 0.8 m,
    1 s + 0.5 s per run), so the stress it measures is steady and the fixed point is reached:
    1669 -> 2234 -> 2235 Pa (native step), 1669 -> 2311 -> 2310 Pa (XLA step), 2026-12-21.
    A 1 s flow on the 25 degree slope does not settle so: its 0.5 s pressure wanders by 30 %
    from run to run (1512, 1677, 1778, 1552, 1060, 1234 Pa), far beyond a 5 % tolerance, and
    whether five runs happen to agree depends on the realization. The last run's F_a and
    sigma_b are the targeted (eta_a, eta_f) through that <sigma> (paper Eqs 3-4)."""
    import dataclasses

    from snowjax.cli import quick_spec
    from snowjax.engine import engine_for
    from snowjax.params import Params
    from snowjax.run import RunSpec
    from snowjax.setup import Start
    from snowjax.sigma_loop import calibrate_sigma

    spec = quick_spec(RunSpec(eta_a=2.2, eta_f=0.9, ground_friction=0.5, start=Start(v_ini=0.0),
                              params=Params(slope=0.0)))
    spec = dataclasses.replace(spec, t_min=1.0, t_max=1.0, record_duration=0.5,
                               steady_window=0.5)
    cal = calibrate_sigma(spec, tolerance=0.05, max_runs=5, log=lambda s: None)
    assert cal.converged and len(cal.history) == 2  # at rest, the first measurement stands
    used = [u for u, _ in cal.history]
    measured = [m for _, m in cal.history]
    assert used[0] == pytest.approx(engine_for(spec).sigma_ref, rel=1e-12)  # lithostatic
    assert used[1:] == pytest.approx(measured[:-1], rel=1e-12)
    assert abs(measured[-1] - used[-1]) <= 0.05 * used[-1]
    assert abs(used[-1] / used[0] - 1) > 0.05  # the measured stress is not the estimate
    p, r_mean = cal.result.params, spec.config.r_mean
    assert float(p.bond_force) == pytest.approx(cal.sigma_ref * 2 * r_mean / 2.2, rel=1e-6)
    assert float(p.bond_strength) == pytest.approx(cal.sigma_ref / 0.9, rel=1e-6)
    assert cal.result.spec.sigma_ref == cal.sigma_ref
    # the loop can start from a finished run's state (reading b after a lithostatic study):
    # time goes on from it, and a state already at its fixed point converges in one run
    again = calibrate_sigma(dataclasses.replace(spec, sigma_ref=cal.sigma_ref), max_runs=1,
                            warm_start=cal.result.final_state, log=lambda s: None)
    assert float(again.result.final_state.time) == pytest.approx(
        float(cal.result.final_state.time) + 1.5, abs=1e-3)
    assert again.converged and again.history[0][0] == cal.sigma_ref


def test_measured_sigma_is_the_mean_pressure_below_the_flow_height():
    from types import SimpleNamespace

    from snowjax.sigma_loop import measured_sigma

    y = np.arange(10) * 0.1
    prof = SimpleNamespace(height=y, pressure=np.where(y <= 0.5, 1000.0 * (1 - y / 0.5), 7e5),
                           flow_height=0.5)
    assert measured_sigma(prof) == pytest.approx(1000.0 * np.mean(1 - y[:6] / 0.5))
    with pytest.raises(ValueError, match="no pressure bin"):
        measured_sigma(SimpleNamespace(height=y, pressure=np.full(10, np.nan), flow_height=0.5))
    with pytest.raises(ParameterError, match="sigma_ref must be None"):
        from snowjax.run import RunSpec

        RunSpec(sigma_ref=-1.0)
