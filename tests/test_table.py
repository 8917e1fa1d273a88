"""The contact table against the pre-table step, and its bookkeeping (one copy per pair)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax.params import Config, Params
from snowjax.rules import ExactRule
from snowjax.state import ContactHistory
from snowjax.step import simulator
from snowjax.system import make_system

from .reference_step import all_pairs, reference_run

F64 = jnp.float64
N_STEPS = 1500


def _column(seed=0):
    """56 disks falling onto a rough ground row under slope gravity, at 1 m/s downslope."""
    cfg = Config(length=0.96, height=0.6, dtype="float64", dt=5e-5, dp_mode=2)
    rng = np.random.default_rng(seed)
    nx, ny = 8, 7
    xs, ys = np.meshgrid((np.arange(nx) + 0.5) * cfg.length / nx, 0.09 + 0.085 * np.arange(ny))
    pos = np.stack([xs.ravel(), ys.ravel()], -1) + rng.uniform(-0.004, 0.004, (nx * ny, 2))
    ground = np.stack([(np.arange(cfg.n_ground) + 0.5) * 2 * cfg.ground_radius,
                       np.zeros(cfg.n_ground)], -1)
    position = np.concatenate([pos, ground])
    radius = np.concatenate([rng.uniform(0.034, 0.046, nx * ny), np.full(cfg.n_ground, 0.04)])
    mobile = np.arange(radius.size) < nx * ny
    system = make_system(radius, mobile, cfg)
    vel = np.zeros_like(position)
    vel[mobile] = rng.normal(0.0, 0.5, (nx * ny, 2))
    vel[mobile, 0] += 1.0
    vel[mobile, 1] -= 1.0
    # bonds form above 40 N and break at 3 kPa: both happen many times within the run
    params = Params(bond_force=40.0, bond_strength=3e3).astype(F64)
    return cfg, system, jnp.asarray(position), jnp.asarray(vel), params


def _pair_history(state, pairs, n):
    """The table's history on a full pair list (rows of ``pairs`` not in the table: 0)."""
    key = lambda i, j: np.asarray(i) * (n + 1) + np.asarray(j)  # noqa: E731
    ti, tj = np.asarray(state.pairs)
    ok = ti < n
    where = {k: c for c, k in enumerate(key(ti[ok], tj[ok]))}
    flat = [np.asarray(h)[ok] for h in state.pair_history]
    out = [np.zeros(pairs.shape[1]) for _ in flat]
    for c, k in enumerate(key(*np.asarray(pairs))):
        if k in where:
            for o, f in zip(out, flat, strict=True):
                o[c] = f[where[k]]
    return ContactHistory(*out)


@pytest.fixture(scope="module")
def both_runs():
    cfg, system, pos, vel, params = _column()
    rule = ExactRule()
    sim = simulator(system, cfg, rule)
    st0 = sim.init_fn(pos, vel)
    n = pos.shape[0]
    pairs = all_pairs(n)
    def body(s, _):
        return sim.step_fn(s, params), s.pair_history.bond

    run_table = jax.jit(lambda s: jax.lax.scan(body, s, None, length=N_STEPS))
    table, bonds = run_table(st0)
    ref = jax.jit(lambda p, v: reference_run(system, cfg, rule, params, p, v, jnp.zeros(n, F64),
                                             ContactHistory.zeros((pairs.shape[1],), F64),
                                             pairs, N_STEPS))
    out = ref(pos, vel)
    # the same reference from a start displaced by 1e-12 m: how far round-off carries here
    shifted = ref(pos + 1e-12 * jnp.asarray(np.random.default_rng(1).normal(size=pos.shape)), vel)
    return dict(cfg=cfg, system=system, table=table, bonds=np.asarray(bonds), ref=out,
                shifted=shifted, pairs=pairs, n=n, sim=sim)


def test_table_step_equals_the_scatter_step_in_fp64(both_runs):
    r = both_runs
    t, (p_ref, v_ref, om_ref, h_ref) = r["table"], r["ref"]
    assert int(t.error) == 0
    assert int(t.rebuilds) >= 3  # the table was rebuilt during the run
    # bonds formed and broke: the bond count rose and fell, many times
    counts = r["bonds"].sum(axis=-1)
    assert counts.max() >= 10 and counts[-1] < counts.max()
    assert int(np.sum(np.diff(counts) < 0)) >= 20
    spread = float(jnp.max(jnp.abs(r["shifted"][0] - p_ref)))
    diff = float(jnp.max(jnp.abs(t.position - p_ref)))
    # Only the order in which forces are summed differs (round-off, ~1e-16 relative per step);
    # a 1e-12 m displacement of the start is the yardstick of what chaos makes of that.
    print(f"table vs scatter step after {N_STEPS} steps: max |dx| = {diff:.3g} m; "
          f"1e-12 m start shift: {spread:.3g} m")
    assert diff < max(spread, 1e-11), (diff, spread)
    np.testing.assert_allclose(np.asarray(t.velocity), np.asarray(v_ref), atol=1e-7)
    np.testing.assert_allclose(np.asarray(t.angular_velocity), np.asarray(om_ref), atol=1e-5)
    h_tab = _pair_history(t, r["pairs"], r["n"])
    np.testing.assert_array_equal(h_tab.bond, np.asarray(h_ref.bond))
    for name in ("shear", "bond_normal", "bond_shear", "bond_moment"):
        np.testing.assert_allclose(getattr(h_tab, name), np.asarray(getattr(h_ref, name)),
                                   atol=1e-6, err_msg=name)


def test_every_pair_once_and_its_reverse_entry_points_back(both_runs):
    t = both_runs["table"]
    n = both_runs["n"]
    nbr = np.asarray(t.neighbors.nbr)
    k, r = nbr.shape
    i, j = np.asarray(t.pairs)
    keys = i[i < n] * (n + 1) + j[i < n]
    assert keys.size == np.unique(keys).size  # no pair twice
    rev_slot, rev_row = np.asarray(t.neighbors.rev_slot), np.asarray(t.neighbors.rev_row)
    rows = np.broadcast_to(np.arange(r), rev_row.shape)
    live = rev_row < n
    # reverse entry of row i -> slot (k, j) of its owner j, whose neighbour is i
    assert np.all(nbr[rev_slot[live], rev_row[live]] == rows[live])
    # every owned slot between two rowed disks has exactly one reverse entry
    owned = (nbr < r)
    assert int(owned.sum()) == int(live.sum())


def test_forces_on_both_ends_cancel_exactly(both_runs):
    """Per-disk forces from the table sum to zero over a free gas (no ground, no gravity):
    each pair's two shares are the same number with opposite signs."""
    from snowjax.space import strip
    from snowjax.step import _table_forces

    cfg = Config(length=0.96, height=0.6, dtype="float64", dt=5e-5)
    rng = np.random.default_rng(3)
    pos = np.stack([rng.uniform(0, 0.96, 40), rng.uniform(0.1, 0.6, 40)], -1)
    system = make_system(rng.uniform(0.04, 0.06, 40), np.ones(40, bool), cfg)
    sim = simulator(system, cfg, ExactRule())
    st = sim.init_fn(pos, rng.normal(size=(40, 2)), rng.normal(size=40))
    st = st._replace(history=st.history._replace(
        shear=jnp.asarray(rng.normal(size=st.history.shear.shape))))
    f, tq, res = _table_forces(st, st.neighbors.nbr, sim.builder.n_rows, system,
                               Params(gravity=0.0).astype(F64), cfg, ExactRule(),
                               strip(cfg.length).wrap, st.step)
    assert int(jnp.sum(res.touching)) >= 10
    total = np.asarray(jnp.sum(f, axis=0))
    scale = float(jnp.sum(jnp.abs(f)))
    assert np.all(np.abs(total) <= 1e-14 * scale), (total, scale)


def test_a_bonded_pair_stays_listed_whatever_its_distance():
    """A rebuild keeps a bonded pair that has moved out of the cutoff, with its history; an
    unbonded pair that leaves is dropped without an error."""
    from snowjax.setup import bond_all_contacts

    cfg = Config(length=1.6, height=0.6, dtype="float64", dt=5e-5)
    system = make_system([0.04, 0.04, 0.04], [True, True, True], cfg)
    sim = simulator(system, cfg, ExactRule())
    pos = np.array([[0.5, 0.3], [0.579, 0.3], [1.2, 0.3]])  # 0 and 1 touch, 2 is far away
    st = bond_all_contacts(sim.init_fn(pos, np.zeros((3, 2))), system, cfg.length)
    st = st._replace(history=st.history._replace(bond_normal=st.history.bond * -3.0,
                                                 bond_moment=st.history.bond * 0.25))
    assert float(jnp.sum(st.pair_history.bond)) == 1.0
    apart = st._replace(position=st.position.at[1, 0].set(1.0))  # 0.5 m apart
    for moved in (st, apart):
        kept = sim.rebuild_fn(moved)
        assert int(kept.error) == 0
        for name in ("bond", "bond_normal", "bond_moment"):
            assert float(jnp.sum(getattr(kept.pair_history, name))) == float(
                jnp.sum(getattr(st.pair_history, name))), name
        ti, tj = np.asarray(kept.pairs)
        assert {(int(a), int(b)) for a, b in zip(ti, tj, strict=True) if a < 3} == {(0, 1)}
    plain = sim.init_fn(pos, np.zeros((3, 2)))  # no bond: the pair that leaves is dropped
    gone = sim.rebuild_fn(plain._replace(position=apart.position))
    assert int(gone.error) == 0 and int(np.sum(np.asarray(gone.pairs)[0] < 3)) == 0


@pytest.mark.parametrize("kernel", ["xla", "native"])
def test_a_bond_stretched_beyond_the_skin_breaks_at_its_strength(kernel):
    """Two bonded disks fly apart head-on (no gravity, no damping) and only the bond holds
    them. Its strength is reached at a stretch of 2.5 skins, beyond the cell search's reach:
    the run must rebuild with the pair still listed, break the bond in the step whose tension
    reaches sigma_b, conserve momentum, and leave the disks at the speed that energy
    conservation gives (v'^2 = v^2 - k s_b^2 / mu)."""
    from snowjax import native
    from snowjax.setup import bond_all_contacts

    if kernel == "native" and not native.available():
        pytest.skip(f"native kernels unavailable: {native.build_error()}")
    cfg = Config(length=1.6, height=0.6, dtype="float64", dt=2e-5, step_kernel=kernel)
    r, overlap = 0.04, 1e-9
    system = make_system([r, r], [True, True], cfg)
    sim = simulator(system, cfg, ExactRule())
    k = 1.0e6  # kb_n A_b = E_b / (2 r) * 2 r [N/m] at the default E_b = 1 MPa
    s_b = 2.5 * cfg.skin
    sigma_b = k * s_b / (2 * r)
    params = Params(gravity=0.0, bond_force=1e12, bond_strength=sigma_b, damping_normal=0.0,
                    damping_shear=0.0).astype(F64)
    assert float(params.bond_youngs_modulus) == k
    mu = 0.5 * float(system.mass[0])
    v = 1.4 * s_b * np.sqrt(k / mu)  # the undamped amplitude would be 1.4 s_b
    pos = np.array([[0.8 - r + overlap / 2, 0.3], [0.8 + r - overlap / 2, 0.3]])
    vel = np.array([[-v / 2, 0.0], [v / 2, 0.0]])
    st = bond_all_contacts(sim.init_fn(pos, vel), system, cfg.length)
    step = jax.jit(lambda s: sim.step_fn(s, params))
    gaps, bonds, rebuilds = [], [], []
    for _ in range(4000):
        st = step(st)
        assert int(st.error) == 0
        d = float(st.position[1, 0] - st.position[0, 0])
        gaps.append(d - 2 * r)
        bonds.append(float(jnp.sum(st.pair_history.bond)))
        rebuilds.append(int(st.rebuilds))
        if bonds[-1] == 0.0 and gaps[-1] > 3 * s_b:
            break
    gaps, bonds = np.array(gaps), np.array(bonds)
    b = int(np.argmax(bonds == 0.0))  # the step that broke it
    assert b > 0 and bonds[:b].min() == 1.0 and bonds[b:].max() == 0.0
    assert gaps[b - 1] > 2 * cfg.skin and rebuilds[b - 1] >= 2  # listed beyond the skin
    # tension k (gap + overlap) / A_b: below sigma_b before the break, reached in its step
    # (the stretch of a step is known to one step's motion, v dt)
    assert k * (gaps[b - 1] + overlap) < sigma_b * 2 * r
    assert abs(gaps[b] + overlap - s_b) <= v * cfg.dt
    after = float(st.velocity[1, 0] - st.velocity[0, 0])
    expect = np.sqrt(v**2 - k * s_b**2 / mu)
    assert after == pytest.approx(expect, rel=0.01)
    p = np.asarray(st.velocity[:, 0]) * np.asarray(system.mass)
    assert abs(p.sum()) <= 1e-12 * abs(p).sum()


def test_the_bucketed_grid_gives_the_exact_grids_profiles_and_compiles_once_per_bucket(
        monkeypatch):
    """coarse_grain_frames computes on a grid rounded up to GRID_ROWS_BUCKET rows and cuts it
    back. The profiles equal those of the exact grid (a bucket of 1 row), and eight flow tops
    one row apart (eight row counts) compile at most two buckets x two variants, not 16."""
    import snowjax.recording as rec
    from snowjax import coarse_grain as cg
    from snowjax.recording import ProfileSet
    from snowjax.run import coarse_grain_frames, snapshot

    cfg, system, pos, vel, params = _column()
    rule = ExactRule()
    sim = simulator(system, cfg, rule)
    f = jax.jit(lambda s: snapshot(s, system, params, cfg, rule))(sim.init_fn(pos, vel))
    monkeypatch.setattr(rec, "GRID_ROWS_BUCKET", 1)
    exact = coarse_grain_frames([f, f], cfg)
    monkeypatch.setattr(rec, "GRID_ROWS_BUCKET", 8)
    bucketed = coarse_grain_frames([f, f], cfg)
    for name in ProfileSet._fields:
        np.testing.assert_allclose(getattr(bucketed, name), getattr(exact, name), rtol=1e-12,
                                   atol=0.0, equal_nan=True, err_msg=name)
    assert np.nanmax(exact.velocity) > 0 and exact.flow_height > 0
    top = int(np.argmax(np.asarray(f.positions)[:, 1]))
    dy = 2.0 * cfg.r_mean
    before, rows = cg._profiles._cache_size(), set()
    for k in range(8):  # the highest disk k rows higher: the grid grows by k rows
        g = f._replace(positions=f.positions.at[top, 1].add(k * dy))
        rows.add(coarse_grain_frames([g, g], cfg).height.size)
    assert len(rows) == 8
    assert cg._profiles._cache_size() - before <= 4


def test_frames_of_two_table_sizes_coarse_grain_as_one():
    """A reallocation during the recording makes later frames longer: the profiles do not
    depend on how many empty slots a frame carries."""
    from snowjax.run import coarse_grain_frames, snapshot

    cfg, system, pos, vel, params = _column()
    rule = ExactRule()
    sim = simulator(system, cfg, rule)
    small, big = sim.init_fn(pos, vel), sim.init_fn(pos, vel, extra_capacity=2)
    snap = jax.jit(lambda s: snapshot(s, system, params, cfg, rule))
    f_small, f_big = snap(small), snap(big)
    assert f_small.pair_i.shape[0] < f_big.pair_i.shape[0]
    mixed = coarse_grain_frames([f_small, f_big], cfg)
    same = coarse_grain_frames([f_big, f_big], cfg)
    for name in ("velocity", "pressure", "volume_fraction", "stress_xy"):
        np.testing.assert_allclose(getattr(mixed, name), getattr(same, name), rtol=1e-10,
                                   atol=1e-12, err_msg=name)
    assert np.nanmax(same.pressure) > 0


@pytest.mark.parametrize(("dtype", "radius"), [("float32", 0.035), ("float64", 0.04)])
def test_a_start_states_bands_are_those_of_a_rebuild_at_the_band_edges(dtype, radius):
    """The bands a State starts with (built eagerly) equal the ones the compiled rebuild
    gives, for heights within 3 ulps of band edges where a true division and XLA's product
    with the reciprocal floor to different bands (a host division broke this, session 40)."""
    from tests.helpers import make_sim

    cfg = Config(length=3.2, dt=2e-5, dtype=dtype)
    dt = np.dtype(dtype)
    _, sim = make_sim([radius] * 8, [True] * 8, cfg)
    b = sim.builder
    off, bh = dt.type(b.y_offset), dt.type(b.band_height)
    ys = []
    for k in range(2, 50):
        for s in range(-3, 4):
            y = dt.type(k * b.band_height - b.y_offset)
            for _ in range(abs(s)):
                y = np.nextafter(y, dt.type(np.inf if s > 0 else -np.inf))
            if np.floor((y + off) / bh) != np.floor((y + off) * (dt.type(1) / bh)) \
                    and 0.2 < y < 3.0 and len(ys) < 8:
                ys.append(y)
    assert len(ys) >= 3, f"only {len(ys)} band edges where the two divisions differ"
    ys = ys + [dt.type(1.0)] * (8 - len(ys))
    pos = np.array([[0.3 * j + 0.1, y] for j, y in enumerate(ys)], dtype=dt)
    st = sim.init_fn(pos, np.zeros_like(pos))
    rebuilt = jax.jit(sim.rebuild_fn)(st)
    np.testing.assert_array_equal(np.asarray(st.band), np.asarray(rebuilt.band))
