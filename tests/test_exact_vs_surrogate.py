"""Exact versus surrogate bond rules on a small periodic flow (the per-flow half of the suite;
the per-contact convergence, vmap consistency and gradient checks are in tests/test_rules.py and
tests/test_sweep.py).

The flow: ~200 disks on a 0.96 m x 1.3 m column (three packings, seeds 0-2), eta_a = 0.1,
eta_f = 1, mu_g = 0.5, V_ini = 1 m/s, 0.3 s of flow (fp64). At eta_a = 0.1 the aggregation force
F_a is high, so the exact rule forms only a few bonds, while a wide logistic gives every touching
contact a partial bond sigmoid(-1/w) (0.12 at w = 0.5): a regime where the width matters.

Observables: the bond count (sum of bond states) averaged over the last 0.1 s, and the
velocity profile (mean downslope velocity of the disks in five height bins, same average).
The run-to-run spread is the standard deviation of the exact rule over the three packings.
Measured (2026-12-13): exact bond count 2.4 +- 3.9, w = 0.01 2.6, w = 0.5 54; RMS profile
difference to the exact rule 0.02 m/s (w = 0.01) and 0.16 m/s (w = 0.5) against an RMS seed
spread of 0.27 m/s; surface bin 1.354 +- 0.012 m/s exact, 1.32 (w = 0.01), 1.06 (w = 0.5).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.params import Config
from snowjax.rules import ExactRule, SmoothRule
from snowjax.run import RunSpec, make_params
from snowjax.setup import Start, build_column, initial_velocity
from snowjax.step import simulator

CFG = Config(length=0.96, height=1.3, dtype="float64")
SPEC = RunSpec(eta_a=0.1, eta_f=1.0, ground_friction=0.5, config=CFG)
EDGES = np.array([0.0, 0.3, 0.6, 0.9, 1.2, 3.0])  # m above the ground-disk centres
RULES = {"exact": ExactRule(), "small": SmoothRule(0.01), "large": SmoothRule(0.5)}
SEEDS = (0, 1, 2)


def _flow(column, rule):
    mass = float(np.sum(np.where(column.system.mobile, column.system.mass, 0.0)))
    params, _ = make_params(SPEC, mass)
    mobile = np.asarray(column.system.mobile)
    vel = initial_velocity(column.position, mobile, Start(v_ini=1.0), CFG)
    sim = simulator(column.system, CFG, rule)

    def obs(s):
        valid = s.pairs[0] < s.position.shape[0]
        bonds = jnp.sum(jnp.where(valid, s.pair_history.bond, 0.0))
        return bonds, s.velocity[:, 0], s.position[:, 1]

    @jax.jit
    def go(s):
        s = jax.lax.fori_loop(0, 2000, lambda k, s: sim.step_fn(s, params), s)

        def sample(s, _):
            s = jax.lax.fori_loop(0, 100, lambda k, s: sim.step_fn(s, params), s)
            return s, obs(s)

        return jax.lax.scan(sample, s, None, length=10)

    final, (bonds, vx, y) = go(sim.init_fn(column.position, vel))
    assert int(final.error) == 0
    vx, y = np.asarray(vx)[:, mobile], np.asarray(y)[:, mobile]
    profile = [vx[(y >= a) & (y < b)].mean() for a, b in zip(EDGES[:-1], EDGES[1:], strict=True)]
    return float(np.mean(bonds)), np.array(profile)


@pytest.fixture(scope="module")
def table():
    out = {name: {"bonds": [], "profile": []} for name in RULES}
    for seed in SEEDS:
        column = build_column(CFG, seed)
        for name, rule in RULES.items():
            b, p = _flow(column, rule)
            out[name]["bonds"].append(b)
            out[name]["profile"].append(p)
    return {k: {q: np.array(v) for q, v in d.items()} for k, d in out.items()}


def test_small_width_matches_the_exact_rule_within_the_seed_spread(table):
    ex, sm = table["exact"], table["small"]
    bond_spread = np.std(ex["bonds"], ddof=1)
    prof_spread = np.sqrt(np.mean(np.std(ex["profile"], axis=0, ddof=1) ** 2))
    assert abs(np.mean(sm["bonds"]) - np.mean(ex["bonds"])) <= bond_spread
    prof_diff = np.sqrt(np.mean((sm["profile"].mean(0) - ex["profile"].mean(0)) ** 2))
    assert prof_diff <= prof_spread
    # the flow is really flowing and the profile is sheared (not a trivial agreement)
    assert np.all(ex["profile"][:, -1] > 1.0) and np.all(ex["profile"][:, -1] > ex["profile"][:, 0])


def test_large_width_differs_measurably_from_the_exact_rule(table):
    ex, sm, lg = table["exact"], table["small"], table["large"]
    bond_spread = np.std(ex["bonds"], ddof=1)
    # partial bonds on every touching contact: far more bond state than the exact rule forms
    assert np.mean(lg["bonds"]) - np.mean(ex["bonds"]) > 5.0 * bond_spread
    # ... which makes the column cohesive and slows its upper part
    surface_spread = np.std(ex["profile"][:, -1], ddof=1)
    surf_lg = np.mean(ex["profile"][:, -1]) - np.mean(lg["profile"][:, -1])
    assert surf_lg > 5.0 * surface_spread
    diff_sm = np.sqrt(np.mean((sm["profile"].mean(0) - ex["profile"].mean(0)) ** 2))
    diff_lg = np.sqrt(np.mean((lg["profile"].mean(0) - ex["profile"].mean(0)) ** 2))
    assert diff_lg > 3.0 * diff_sm
