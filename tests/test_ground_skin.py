"""The ground skin: a flowing disk's pairs with the fixed ground get a skin of their own.

A block sliding over the ground rebuilds once per (1 - rebuild_safety) ground_skin of slide
instead of once per skin, and misses no contact; the physics does not depend on it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax import native
from snowjax.neighbors import displacement_criterion
from snowjax.params import Config, ParameterError, Params
from snowjax.rules import ExactRule
from snowjax.setup import bond_all_contacts
from snowjax.step import needs_rebuild, simulator
from snowjax.system import make_system

F64 = jnp.float64


def test_the_criterion_bounds_each_pair_kind_against_its_own_skin():
    """For two flowing disks in the same or adjacent bands, |Delta_i - Delta_j| <= criterion;
    for a flowing disk within ``zone_bands`` of a fixed one, ratio |Delta_i| <= criterion."""
    rng = np.random.default_rng(1)
    n, n_bands = 60, 6
    for trial in range(50):
        ratio = rng.choice([1.0, 0.5, 1 / 3])
        zone = int(rng.integers(1, 3))
        band = rng.integers(0, n_bands, n)
        mobile = rng.random(n) < 0.7
        disp = rng.normal(0.0, 0.01, (n, 2)) + np.array([rng.normal(0.0, 0.3), 0.0])
        disp[~mobile] = 0.0
        c = float(displacement_criterion(jnp.asarray(disp), jnp.asarray(band, jnp.int32),
                                         jnp.asarray(mobile), n_bands, zone, ratio))
        i, j = np.triu_indices(n, 1)
        gap = np.linalg.norm(disp[i] - disp[j], axis=1)
        flowing = (np.abs(band[i] - band[j]) <= 1) & mobile[i] & mobile[j]
        assert gap[flowing].max() <= c * (1 + 1e-12), (trial, "flowing")
        ground = (np.abs(band[i] - band[j]) <= zone) & (mobile[i] != mobile[j])
        assert ratio * gap[ground].max() <= c * (1 + 1e-12), (trial, "ground")
    # a rigid slide by 0.03 m over the ground, one band up: the ground term alone
    band = jnp.array([1, 1, 0, 0], jnp.int32)
    mobile = jnp.array([True, True, False, False])
    slide = jnp.array([[0.03, 0.0], [0.03, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert float(displacement_criterion(slide, band, mobile, 2, 1, 0.5)) == pytest.approx(0.015)
    # three bands up it cannot reach the ground before a rebuild: no ground term
    band = jnp.array([3, 3, 0, 0], jnp.int32)
    assert float(displacement_criterion(slide, band, mobile, 4, 1, 0.5)) == 0.0


def _block(ground_skin):
    """A bonded block of three rows of 11 disks on the ground row of 12 (L = 0.96 m): out of
    step with the ground's bumps, it slides at an almost constant height."""
    cfg = Config(length=0.96, height=0.3, dtype="float64", dt=5e-5, ground_skin=ground_skin)
    nx = 11
    a = cfg.length / nx
    r = 0.5 * a + 1e-4  # neighbours overlap by 0.2 mm: each lattice pair is bonded
    dy = np.sqrt((2 * r - 2e-4) ** 2 - (0.5 * a) ** 2)
    ng = cfg.n_ground
    ground = np.stack([(np.arange(ng) + 0.5) * 2 * cfg.ground_radius, np.zeros(ng)], -1)
    x0 = np.arange(nx) * a
    gap = (x0[:, None] - ground[None, :, 0] + 0.5 * cfg.length) % cfg.length - 0.5 * cfg.length
    reach = r + cfg.ground_radius
    y0 = np.max(np.sqrt(np.clip(reach**2 - gap**2, 0.0, None)))  # resting on its highest disk
    pos = np.concatenate([np.stack([(np.arange(nx) + 0.5 * (k % 2)) * a,
                                    np.full(nx, y0 + dy * k)], -1) for k in range(3)])
    radius = np.concatenate([np.full(pos.shape[0], r), np.full(ng, cfg.ground_radius)])
    mobile = np.arange(radius.size) < pos.shape[0]
    system = make_system(radius, mobile, cfg)
    vel = np.zeros((radius.size, 2))
    vel[mobile, 0] = 2.0
    return cfg, system, np.concatenate([pos, ground]), vel


def _unlisted_contacts(state, system, length):
    """How many touching pairs (not both fixed) the table does not list."""
    n = state.position.shape[0]
    idx = state.neighbors.idx
    listed = jnp.zeros((n + 1, n + 1), bool).at[idx[0], idx[1]].set(True)[:n, :n]
    d = state.position[:, None, :] - state.position[None, :, :]
    dx = d[..., 0] - length * jnp.round(d[..., 0] / length)
    touch = jnp.hypot(dx, d[..., 1]) < system.radius[:, None] + system.radius[None, :]
    mob = system.mobile
    want = touch & jnp.triu(jnp.ones((n, n), bool), 1) & (mob[:, None] | mob[None, :])
    return jnp.sum(want & ~listed).astype(jnp.int32)


def _slide(ground_skin, kernel, steps=3000):
    cfg, system, pos, vel = _block(ground_skin)
    cfg = cfg.replace(step_kernel=kernel)
    params = Params(ground_friction=0.1, bond_force=1e12, bond_strength=1e12).astype(F64)
    sim = simulator(system, cfg, ExactRule(), auto_rebuild=False)

    def body(_, carry):
        s, missed = carry
        s = jax.lax.cond(needs_rebuild(s, sim), sim.rebuild_fn, lambda s: s, s)
        missed = missed + _unlisted_contacts(s, system, cfg.length)  # what the law sees
        return sim.step_fn(s, params), missed

    run = jax.jit(lambda s: jax.lax.fori_loop(0, steps, body, (s, jnp.zeros((), jnp.int32))))
    st, missed = run(bond_all_contacts(sim.init_fn(pos, vel), system, cfg.length))
    return sim, st, int(missed)


@pytest.mark.parametrize("kernel", ["xla", "native"])
def test_a_block_sliding_over_the_ground_rebuilds_per_ground_skin_and_misses_no_contact(kernel):
    if kernel == "native" and not native.available():
        pytest.skip(f"no native kernel: {native.build_error()}")
    skin = Config().skin
    plain, a, missed_a = _slide(None, kernel)
    wide, b, missed_b = _slide(3 * skin, kernel)
    assert plain.builder.ground_skin == skin and wide.builder.ground_skin == 3 * skin
    assert int(a.error) == 0 and int(b.error) == 0
    assert missed_a == 0 and missed_b == 0
    mob = np.asarray(plain.system.mobile)
    assert float(np.mean(np.asarray(b.velocity)[mob, 0])) > 2.0  # still sliding
    # the slide (0.32 m) sets the rebuilds: one per 0.018 m of it, or per 0.054 m (19 and 6)
    assert int(a.rebuilds) >= 15 and int(b.rebuilds) <= int(a.rebuilds) / 2.5, (
        int(a.rebuilds), int(b.rebuilds))
    # a listed pair that does not touch adds zero force, so which pairs are listed beyond
    # contact, and when the table is rebuilt, leave the flow as it was: bit for bit here,
    # round-off where the rows' other lengths reorder a per-disk sum
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0,
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(b.velocity), np.asarray(a.velocity), rtol=0,
                               atol=1e-9)


def test_a_fixed_disk_with_a_row_keeps_the_flow_skin():
    # a fixed disk numbered before a flowing one pairs through the flow's cells
    cfg = Config(length=0.96, dtype="float64", ground_skin=0.07)
    system = make_system([0.04, 0.04, 0.04], [False, True, False], cfg)
    sim = simulator(system, cfg, ExactRule())
    assert sim.builder.ground_skin == cfg.skin and sim.builder.ground_ratio == 1.0
    system = make_system([0.04, 0.04, 0.04], [True, False, False], cfg)
    assert simulator(system, cfg, ExactRule()).builder.ground_ratio == pytest.approx(
        cfg.skin / 0.07)


@pytest.mark.parametrize("bad", [0.0, -0.01, float("nan"), "wide"])
def test_a_bad_ground_skin_is_refused(bad):
    with pytest.raises(ParameterError, match="ground_skin"):
        Config(ground_skin=bad)
