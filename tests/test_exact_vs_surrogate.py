"""Exact versus surrogate bond rules on a small periodic flow (the per-flow half of the suite;
the per-contact convergence, vmap consistency and gradient checks are in tests/test_rules.py and
tests/test_sweep.py).

The flow: ~200 disks on a 0.96 m x 1.3 m column (three packings, seeds 0-2), eta_a = 0.1,
eta_f = 1, mu_g = 0.5, V_ini = 1 m/s, 0.3 s of flow (fp64). At eta_a = 0.1 the aggregation force
F_a is high, so the exact rule forms only a few bonds, while a wide logistic gives every touching
contact a partial bond sigmoid(-1/w) (0.12 at w = 0.5): a regime where the width matters.

Observables: the bond count (sum of bond states) averaged over the last 0.1 s, and the
velocity profile (mean downslope velocity of the disks in five height bins, same average).
Each rule runs on the same three packings, so the comparisons use the paired (same packing)
differences and their standard error over the packings, which leave out the packings' own
spread. Measured (2026-12-17, on the contact table): exact bond count 0.80, 0.20, 0.20 (mean
0.40), w = 0.01 0.34, w = 0.5 47.2; paired bond difference w = 0.01 - exact -0.06 +- 0.33;
paired profile differences (w = 0.01) -0.088 +- 0.078, 0.040 +- 0.010, 0.001 +- 0.008,
-0.004 +- 0.009, 0.010 +- 0.012 m/s (bins from the ground up; pooled over the bins, +- 0.036),
against a seed spread of the exact profile of 0.28, 0.14, 0.20, 0.16, 0.12 m/s; w = 0.5 is
0.39 m/s slower in the top bin (pooled error 0.078). Since issue 15 (the smooth rule keeps the
stored bond load instead of rescaling it by kept / new) the wide rule's partial bonds slow the
profile much less: 2026-12-18, w = 0.5: -0.064 m/s in the top bin (1.8 pooled errors), w = 1:
-0.19 m/s (3.3), so the profile check's power is no longer shown by a wide surrogate here; the
bond state still is (test below). A per-bin check at 3 of each bin's own
errors is not supported by three packings: the 0.3-0.6 m bin differs by 4.2 of its (2 degrees
of freedom) errors, and a different chaotic realisation (a changed rounding) moves that.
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

    n = column.position.shape[0]
    radius, free = jnp.asarray(column.system.radius), jnp.asarray(mobile)

    def touching(s):
        """The listed pairs of two mobile disks that overlap (those the rule may bond)."""
        i, j = s.pairs
        valid = i < n
        i, j = jnp.where(valid, i, 0), jnp.where(valid, j, 0)
        d = s.position[i] - s.position[j]
        d = d.at[:, 0].add(-CFG.length * jnp.round(d[:, 0] / CFG.length))  # periodic in x
        over = radius[i] + radius[j] - jnp.sqrt(jnp.sum(d * d, axis=1))
        return jnp.sum(valid & (over > 0) & free[i] & free[j])

    def obs(s_before, s):
        valid = s.pairs[0] < n
        bonds = jnp.sum(jnp.where(valid, s.pair_history.bond, 0.0))
        return bonds, touching(s_before), s.velocity[:, 0], s.position[:, 1]

    @jax.jit
    def go(s):
        s = jax.lax.fori_loop(0, 2000, lambda k, s: sim.step_fn(s, params), s)

        def sample(s, _):
            s = jax.lax.fori_loop(0, 99, lambda k, s: sim.step_fn(s, params), s)
            after = sim.step_fn(s, params)  # its bond states follow from the geometry of s
            return after, obs(s, after)

        return jax.lax.scan(sample, s, None, length=10)

    final, (bonds, contacts, vx, y) = go(sim.init_fn(column.position, vel))
    assert int(final.error) == 0
    vx, y = np.asarray(vx)[:, mobile], np.asarray(y)[:, mobile]
    profile = [vx[(y >= a) & (y < b)].mean() for a, b in zip(EDGES[:-1], EDGES[1:], strict=True)]
    return np.asarray(bonds), np.asarray(contacts), np.array(profile)


@pytest.fixture(scope="module")
def table():
    out = {name: {"bonds": [], "samples": [], "profile": []} for name in RULES}
    for seed in SEEDS:
        column = build_column(CFG, seed)
        for name, rule in RULES.items():
            b, c, p = _flow(column, rule)
            out[name]["bonds"].append(float(np.mean(b)))
            out[name]["samples"].append((b, c))  # bond sum and touching contacts per sample
            out[name]["profile"].append(p)
    return {k: {q: np.array(v) for q, v in d.items()} for k, d in out.items()}


def _paired(table, rule, key):
    """Mean over the packings of (rule - exact) and its standard error."""
    d = table[rule][key] - table["exact"][key]
    return d.mean(0), d.std(0, ddof=1) / np.sqrt(d.shape[0])


def _paired_profile(table, rule):
    """Per-bin mean over the packings of (rule - exact) profile, and one standard error for
    all bins from the scatter pooled over the bins (5 bins x 2 = 10 degrees of freedom: three
    packings alone give each bin's error with 2, uncertain by a factor ~2)."""
    d = table[rule]["profile"] - table["exact"]["profile"]  # [packings, bins]
    n, bins = d.shape
    mean = d.mean(0)
    pooled = np.sqrt(np.sum((d - mean) ** 2) / (bins * (n - 1)))
    return mean, pooled / np.sqrt(n)


def test_small_width_matches_the_exact_rule_within_the_seed_spread(table):
    ex = table["exact"]
    # paired bond counts: no difference beyond 3 standard errors (measured -0.06 +- 0.33)
    mean, se = _paired(table, "small", "bonds")
    assert abs(mean) <= 3 * se, (mean, se)
    # the paired profile: every bin within 4 pooled standard errors (measured: at most 2.4,
    # error 0.036 m/s; see the module docstring for the wide surrogate)
    mean, se = _paired_profile(table, "small")
    assert np.all(np.abs(mean) <= 4 * se), (mean, se)
    # the flow is really flowing and the profile is sheared (not a trivial agreement)
    assert np.all(ex["profile"][:, -1] > 1.0) and np.all(ex["profile"][:, -1] > ex["profile"][:, 0])


def test_large_width_gives_every_touching_contact_a_partial_bond(table):
    # a contact force F_c >= 0 gives every touching contact a state of at least
    # sigmoid(-1/w) = 0.119 at w = 0.5, in every sample (the bound is exact: the states are
    # those of the step that starts from the geometry counted; measured 1.32-1.38 times the
    # bound over 220-300 contacts, seed 0, 2026-12-21, before the rebuild fix)
    floor = float(jax.nn.sigmoid(-1.0 / RULES["large"].width))
    for bonds, contacts in table["large"]["samples"]:
        assert np.all(contacts > 50), contacts  # a packed flow, so the bound says something
        assert np.all(bonds >= floor * contacts * (1 - 1e-9)), (bonds, floor * contacts)
    # the exact rule at eta_a = 0.1 bonds few of them (measured 0.2-6.9 against 43-47): the
    # paired difference stands out of the packings' scatter
    mean, se = _paired(table, "large", "bonds")
    assert mean > 10 * se, (mean, se)
