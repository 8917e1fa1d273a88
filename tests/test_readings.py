"""The paper's unstated choices as Config options (docs/MODEL.md §4): each option's defining
behaviour on one pair of disks, and the defaults unchanged."""

import functools
import math

import jax
import jax.numpy as jnp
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
            cfg.bonded_dashpot) == ("every-step", 1, 1.0, "linear")
    for bad, match in ((dict(bond_formation="sometimes"), "bond_formation must be one of"),
                       (dict(formation_interval=0), "formation_interval must be an integer"),
                       (dict(bond_moment_factor=1.5), r"bond_moment_factor must be in \[0, 1\]"),
                       (dict(bonded_dashpot="bond"), "bonded_dashpot must be one of")):
        with pytest.raises(ParameterError, match=match):
            config64(**bad)
