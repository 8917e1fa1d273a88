"""Tests of the coarse-graining: kernels, fields of known configurations, virial, profiles."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from snowjax import coarse_grain as cg

H = 0.048  # kernel width, 1.2 r_bar
RBAR = 0.04
RG = 0.04  # ground radius
W0 = 5.0 / (math.pi * H**2)  # 2D kernel peak

# Two shared grids, so that most tests reuse compiled functions.
LA = 1.6  # the paper's spacing: 20 columns x 14 rows of 0.08 m
YA, DXA, _ = cg.default_grid(1.0)
LF, DF = 0.8, 0.008  # a fine grid (h / 6), reaching below the ground for the binned cells
YF = -0.08 + DF * np.arange(81)


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def _bucket(k, lo=64):
    """Pad sizes to powers of two so that tests share compiled functions."""
    return max(lo, 1 << (max(k, 1) - 1).bit_length())


def snapshot(
    pos,
    vel=None,
    rad=None,
    mobile=None,
    pairs=(),
    forces=None,
    bonded=None,
    L=None,
    active=None,
    rho_p=500.0,
    n_pad=None,
):
    """Build a Snapshot from numpy arrays; pairs is a list of (i, j); branch = x_i - x_j.

    Pair indices >= len(pos) mean padding. Particles are padded (to n_pad or a power of two)
    with massless fixed disks far below the grid, and pair slots with padding slots (index N),
    so that tests reuse compiled functions; neither may change any field.
    """
    pos = np.asarray(pos, float)
    n = pos.shape[0]
    vel = np.zeros((n, 2)) if vel is None else np.asarray(vel, float)
    rad = np.full(n, RBAR) if rad is None else np.broadcast_to(np.asarray(rad, float), (n,))
    mobile = np.ones(n, bool) if mobile is None else np.asarray(mobile, bool)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    c = pairs.shape[0]
    pi, pj = pairs[:, 0], pairs[:, 1]
    ii, jj = np.minimum(pi, n - 1), np.minimum(pj, n - 1)
    br = pos[ii] - pos[jj]
    if L is not None:
        br[:, 0] -= L * np.round(br[:, 0] / L)
    forces = np.zeros((c, 2)) if forces is None else np.asarray(forces, float).reshape(c, 2)
    bonded = np.zeros(c) if bonded is None else np.asarray(bonded, float)
    active = np.ones(c, bool) if active is None else np.asarray(active, bool)
    mass = rho_p * np.pi * rad**2
    # padding
    npad = _bucket(n) if n_pad is None else n_pad
    cpad = _bucket(c)
    extra = npad - n
    pos = np.concatenate([pos, np.tile([0.0, -100.0], (extra, 1))])
    vel = np.concatenate([vel, np.zeros((extra, 2))])
    rad = np.concatenate([rad, np.zeros(extra)])
    mass = np.concatenate([mass, np.zeros(extra)])
    mobile = np.concatenate([mobile, np.zeros(extra, bool)])
    pi = np.concatenate([np.where(pi >= n, npad, pi), np.full(cpad - c, npad)])
    pj = np.concatenate([np.where(pj >= n, npad, pj), np.full(cpad - c, npad)])
    br = np.concatenate([br, np.zeros((cpad - c, 2))])
    forces = np.concatenate([forces, np.zeros((cpad - c, 2))])
    bonded = np.concatenate([bonded, np.zeros(cpad - c)])
    active = np.concatenate([active, np.ones(cpad - c, bool)])
    return cg.Snapshot(
        positions=jnp.asarray(pos),
        velocities=jnp.asarray(vel),
        masses=jnp.asarray(mass),
        radii=jnp.asarray(rad),
        mobile=jnp.asarray(mobile),
        pair_i=jnp.asarray(pi),
        pair_j=jnp.asarray(pj),
        force=jnp.asarray(forces),
        branch=jnp.asarray(br),
        active=jnp.asarray(active),
        bonded=jnp.asarray(bonded),
    )


def lattice(L, s, y_lo, y_hi, x_off=0.0):
    """Square lattice of spacing s: columns x = x_off + l s (periodic), rows y_lo + m s."""
    nx = int(round(L / s))
    ny = int(round((y_hi - y_lo) / s)) + 1
    xs = x_off + np.arange(nx) * s
    ys = y_lo + np.arange(ny) * s
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def composite_gl(f, a, b, panels=400, order=8):
    """Composite Gauss-Legendre quadrature of a vectorised f on [a, b]."""
    x, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(a, b, panels + 1)
    lo, hi = edges[:-1, None], edges[1:, None]
    pts = 0.5 * (hi - lo) * x[None, :] + 0.5 * (hi + lo)
    return float(np.sum(0.5 * (hi - lo) * w[None, :] * f(pts)))


def dense_reference(pos, vel, mass, rad, L, y_grid, dx, h):
    """Direct O(grid x particles) numpy evaluation of rho, j, phi and the kinetic stress."""
    nx = int(round(L / dx))
    gx = np.arange(nx) * dx
    ddx = pos[None, None, :, 0] - gx[None, :, None]
    ddx -= L * np.round(ddx / L)
    ddy = pos[None, None, :, 1] - y_grid[:, None, None]
    q = np.minimum(np.hypot(ddx, ddy) / h, 1.0)
    w = 5 / (np.pi * h**2) * (1 - q) ** 3 * (1 + 3 * q)  # [ny, nx, N]
    rho = np.einsum("kln,n->kl", w, mass)
    mom = np.einsum("kln,n,na->kla", w, mass, vel)
    phi = np.einsum("kln,n->kl", w, np.pi * rad**2)
    u = np.where(rho[..., None] > 0, mom / np.where(rho > 0, rho, 1)[..., None], 0)
    vp = vel[None, None, :, :] - u[:, :, None, :]
    kin = np.einsum("kln,n,klna,klnb->klab", w, mass, vp, vp)
    return rho, mom, phi, kin


# ----------------------------------------------------------------------------------------------
# kernels
# ----------------------------------------------------------------------------------------------

_kernel = jax.jit(cg.lucy_kernel)
_kernel_x = jax.jit(cg.lucy_kernel_x_averaged)
_line = jax.jit(cg.lucy_line_integral)


def test_lucy_kernel_integrates_to_one_over_its_disk():
    # tensor Gauss-Legendre in (r, theta): W r is a polynomial of degree 5 in r
    xr, wr = np.polynomial.legendre.leggauss(12)
    r = 0.5 * H * (xr + 1)
    theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    X = r[:, None] * np.cos(theta)[None, :]
    Y = r[:, None] * np.sin(theta)[None, :]
    w = np.asarray(_kernel(np.hypot(X, Y), H))
    total = np.sum(0.5 * H * wr[:, None] * r[:, None] * w * (2 * np.pi / 64))
    assert abs(total - 1.0) < 1e-12
    # independent Cartesian check on a fine grid of the square [-h, h]^2 (zero outside the disk)
    n = 1200
    xs = (np.arange(n) + 0.5) / n * 2 * H - H
    XX, YY = np.meshgrid(xs, xs)
    cart = np.sum(np.asarray(_kernel(np.hypot(XX, YY), H))) * (2 * H / n) ** 2
    assert abs(cart - 1.0) < 1e-6
    assert float(_kernel(0.0, H)) == pytest.approx(W0, rel=1e-14)
    assert float(_kernel(H, H)) == 0.0
    assert float(_kernel(1.5 * H, H)) == 0.0


def test_lucy_kernel_gradients_are_finite_at_zero_edge_and_outside():
    grad = jax.jit(jax.vmap(jax.grad(cg.lucy_kernel), in_axes=(0, None)))
    r = np.array([0.0, 0.3 * H, H, 2 * H])
    g = np.asarray(grad(r, H))
    assert np.all(np.isfinite(g))
    assert abs(g[0]) < 1e-14 * W0 / H  # dW/dr(0) = 0 (round-off of the fused polynomial)
    assert g[2] == 0.0 and g[3] == 0.0
    q = 0.3  # analytic dW/dr = -12 q (1 - q)^2 * 5 / (pi h^3)
    assert g[1] == pytest.approx(-12 * q * (1 - q) ** 2 * W0 / H, rel=1e-12)
    # the internal squared-distance form is safe at r = 0 (a disk exactly on a grid point)
    g2 = jax.grad(lambda p: cg._lucy_r2(jnp.sum(p * p), H))(jnp.zeros(2))
    assert np.all(np.isfinite(np.asarray(g2)))


def test_x_averaged_kernel_is_the_x_integral_of_the_2d_kernel():
    L = 3.2
    for dy in [0.0, 1e-4, 0.01, 0.03, 0.045, 0.0479]:
        a = math.sqrt(max(H**2 - dy**2, 0.0))
        num = composite_gl(lambda x, dy=dy: np.asarray(_kernel(np.hypot(x, dy), H)), -a, a) / L
        assert abs(float(_kernel_x(dy, H, L)) - num) < 1e-12 * W0
    assert float(_kernel_x(0.0, H, L)) == pytest.approx(4 / (np.pi * H * L), rel=1e-14)
    assert float(_kernel_x(1.01 * H, H, L)) == 0.0
    # the 1D kernel integrates over y to 1/L (substitute dy = h sin(t) to remove the sqrt edge)
    integral = composite_gl(
        lambda t: np.asarray(_kernel_x(H * np.sin(t), H, L)) * H * np.cos(t),
        -np.pi / 2,
        np.pi / 2,
    )
    assert abs(integral * L - 1.0) < 1e-12
    # its closed-form cumulative (used for the y cells): 0, 1/2, 1 and the running integral
    cum = jax.jit(cg._wbar_cumulative)
    unit = jax.jit(cg._wbar_unit)
    assert float(cum(-1.0)) == 0.0 and float(cum(0.0)) == 0.5 and float(cum(1.0)) == 1.0
    s = 0.37
    part = composite_gl(lambda c: np.asarray(unit(c)), 0.0, s)
    assert float(cum(s)) == pytest.approx(0.5 + part, abs=1e-13)
    assert float(cum(-s)) == pytest.approx(0.5 - part, abs=1e-13)
    # gradients: analytic derivative against a central difference, finite at 0 and +-1
    gu = jax.jit(jax.vmap(jax.grad(cg._wbar_unit)))
    gc = jax.jit(jax.vmap(jax.grad(cg._wbar_cumulative)))
    c = np.array([-0.8, 0.2, 0.6])
    fd = (np.asarray(unit(c + 1e-6)) - np.asarray(unit(c - 1e-6))) / 2e-6
    np.testing.assert_allclose(np.asarray(gu(c)), fd, rtol=1e-7)
    np.testing.assert_allclose(np.asarray(gc(c)), np.asarray(unit(c)), rtol=1e-14)
    edges = np.array([0.0, 1.0, -1.0, 1.5])
    assert np.all(np.isfinite(np.asarray(gu(edges))))
    assert np.all(np.isfinite(np.asarray(gc(edges))))


def test_line_integral_closed_form_matches_quadrature():
    rng = np.random.default_rng(3)
    m = 20
    p0 = rng.normal(size=(m, 2)) * 0.03
    p1 = p0 + rng.normal(size=(m, 2)) * 0.05
    g = rng.normal(size=(m, 2)) * 0.03
    x, w = np.polynomial.legendre.leggauss(8)
    edges = np.linspace(0, 1, 2001)
    nodes = 0.5 * (edges[1:, None] - edges[:-1, None]) * x + 0.5 * (
        edges[1:, None] + edges[:-1, None]
    )
    weights = (0.5 * (edges[1:, None] - edges[:-1, None]) * w).ravel()
    pts = p0[:, None, :] + nodes.ravel()[None, :, None] * (p1 - p0)[:, None, :] - g[:, None, :]
    ref = np.asarray(_kernel(np.linalg.norm(pts, axis=-1), H)) @ weights
    got = np.asarray(_line(p0, p1, g, H))
    assert np.max(np.abs(got - ref)) < 1e-11 * W0
    assert np.max(ref) > 0.1 * W0  # some segments pass near their point
    # a zero-length segment is the kernel at the point; a segment through g is gradient-safe
    z = jnp.zeros(2)
    gp = jnp.array([0.01, 0.0])
    assert float(_line(z, z, gp, H)) == pytest.approx(float(_kernel(0.01, H)), rel=1e-14)
    grad = jax.grad(lambda q: cg.lucy_line_integral(z, jnp.array([0.05, 0.0]), q, H))(gp)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_gauss_legendre_line_integral_converges_to_the_closed_form():
    rng = np.random.default_rng(4)
    m = 4000
    theta = rng.uniform(0, 2 * np.pi, m)
    p0 = rng.uniform(-0.1, 0.1, (m, 2))
    p1 = p0 + 2 * RBAR * np.stack([np.cos(theta), np.sin(theta)], axis=1)  # |b| = 2 r_bar
    exact = np.asarray(_line(p0, p1, np.zeros((m, 2)), H))
    errs = []
    orders = [1, 2, 4, 8, 16]
    for n in orders:
        s, w = cg._gauss_legendre_01(n)
        assert abs(w.sum() - 1.0) < 1e-14
        pts = p0[:, None, :] + s[None, :, None] * (p1 - p0)[:, None, :]
        vals = np.asarray(_kernel(np.linalg.norm(pts, axis=-1), H))
        errs.append(np.max(np.abs(vals @ w - exact)) / W0)
    errs = np.array(errs)
    assert errs[1] < errs[0] / 2
    assert np.all(errs[2:] < errs[1:-1] / 8)  # algebraic, about n^-4: > 8x per doubling
    assert errs[orders.index(cg.DEFAULT_BRANCH_ORDER)] < 1e-3  # the documented accuracy
    assert errs[0] > 0.1  # a midpoint rule would not do


def _line_on_grid(p0, p1, L, y_grid, d):
    nx = int(round(L / d))
    gx, gy = np.meshgrid(np.arange(nx) * d, y_grid)
    g = np.stack([gx, gy], axis=-1)
    return np.asarray(_line(np.broadcast_to(p0, g.shape), np.broadcast_to(p1, g.shape), g, H))


def test_field_contact_stress_converges_with_branch_order():
    """Through the field code: one contact on the fine grid, against f b * closed form."""
    pos = np.array([[0.40, 0.2], [0.33, 0.17]])
    f = np.array([[3.0, 1.0]])
    snap = snapshot(pos, pairs=[(0, 1)], forces=f)
    b = pos[0] - pos[1]
    exact = (
        np.outer(f[0], b)[None, None] * _line_on_grid(pos[1], pos[0], LF, YF, DF)[..., None, None]
    )
    errs = []
    for n in [2, 8, 24]:
        fl = cg.fields(snap, LF, YF, DF, H, branch_order=n)
        errs.append(np.max(np.abs(np.asarray(fl.contact_stress) - exact)))
    scale = np.abs(np.outer(f[0], b)).max() * W0
    assert errs[1] < 1.5e-3 * scale
    assert errs[2] < 1e-4 * scale
    assert errs[0] > 10 * errs[1] > 10 * errs[2]


# ----------------------------------------------------------------------------------------------
# particle fields
# ----------------------------------------------------------------------------------------------


def random_disks(rng, n=60, L=LA):
    pos = np.stack([rng.uniform(0, L, n), rng.uniform(0.05, 1.0, n)], axis=1)
    return pos, rng.uniform(0.032, 0.048, n)


def test_particle_fields_match_dense_reference():
    rng = np.random.default_rng(5)
    pos, rad = random_disks(rng)
    vel = rng.normal(size=pos.shape) + np.array([5.0, 0.0])
    fl = cg.fields(snapshot(pos, vel, rad), LA, YA, DXA, H)
    rho, mom, phi, kin = dense_reference(pos, vel, 500 * np.pi * rad**2, rad, LA, YA, DXA, H)
    assert rho.max() > 0 and np.abs(kin).max() > 0
    assert np.max(np.abs(np.asarray(fl.density) - rho)) < 1e-12 * rho.max()
    assert np.max(np.abs(np.asarray(fl.momentum) - mom)) < 1e-12 * np.abs(mom).max()
    assert np.max(np.abs(np.asarray(fl.volume_fraction) - phi)) < 1e-12 * phi.max()
    assert np.max(np.abs(np.asarray(fl.kinetic_stress) - kin)) < 1e-10 * np.abs(kin).max()


def test_uniform_velocity_field_is_recovered_exactly():
    rng = np.random.default_rng(6)
    pos, rad = random_disks(rng)
    v0 = np.array([3.7, -0.4])
    snap = snapshot(pos, np.tile(v0, (len(pos), 1)), rad)
    for kw in [{}, {"x_averaged": True}, {"x_averaged": True, "y_binned": True}]:
        fl = cg.fields(snap, LA, YA, DXA, H, **kw)
        valid = np.asarray(fl.valid)
        u = np.asarray(fl.velocity)
        assert valid.sum() > 8
        assert np.max(np.abs(u[valid] - v0)) < 1e-12
        assert np.all(np.isnan(u[~valid]))
        rho = np.asarray(fl.density)
        assert np.max(np.abs(np.asarray(fl.kinetic_stress))) < 1e-12 * rho.max() * (v0 @ v0)


def test_linear_velocity_field_on_a_symmetric_lattice():
    L, s, a = 0.48, 0.005, 4.0  # u_x = a y; the grid spacing 0.08 is 16 lattice spacings
    pos = lattice(L, s, 0.2, 0.6)
    vel = np.stack([a * pos[:, 1], np.zeros(len(pos))], axis=1)
    y_grid = np.arange(0, 0.8 + 1e-9, 0.08)
    fl = cg.fields(snapshot(pos, vel, rad=0.002), L, y_grid, 0.08, H)
    interior = (y_grid >= 0.2 + H) & (y_grid <= 0.6 - H)
    assert interior.sum() == 3
    u = np.asarray(fl.velocity)[interior]
    assert np.max(np.abs(u[..., 0] - a * y_grid[interior, None])) < 1e-12
    assert np.max(np.abs(u[..., 1])) < 1e-12
    # kinetic stress is the kernel-weighted spread of a y about the point: a^2 sum m W dy^2
    n = len(pos)
    _, _, _, kin = dense_reference(
        pos, vel, np.full(n, 500 * np.pi * 0.002**2), np.full(n, 0.002), L, y_grid, 0.08, H
    )
    got = np.asarray(fl.kinetic_stress)[interior]
    assert np.max(np.abs(got - kin[interior])) < 1e-10 * np.abs(kin[interior]).max()
    assert np.all(got[..., 0, 0] > 0)


def test_lattice_density_and_mass_conservation_in_x_averaged_mode():
    L, dy = 0.96, 0.08
    y_grid = np.arange(0, 1.2 + 1e-9, dy)
    r, rho_p = 0.004, 500.0
    m = rho_p * np.pi * r**2
    interior = (y_grid > 0.3 + H + dy / 2) & (y_grid < 0.9 - H - dy / 2)
    # binned: exact density in interior cells and exact discrete mass
    s = dy / 4  # the cell height is a multiple of the lattice spacing
    pos = lattice(L, s, 0.3 + 0.5 * s, 0.9 - 0.5 * s)
    fb = cg.fields(
        snapshot(pos, rad=r, n_pad=2048), L, y_grid, dy, H, x_averaged=True, y_binned=True
    )
    rho_b = np.asarray(fb.density)[:, 0]
    assert np.asarray(fb.density).shape == (len(y_grid), 1)
    assert np.max(np.abs(rho_b[interior] / (m / s**2) - 1)) < 1e-12
    assert abs(rho_b.sum() * dy * L / (m * len(pos)) - 1) < 1e-12
    phi_b = np.asarray(fb.volume_fraction)[:, 0]
    assert np.max(np.abs(phi_b[interior] - np.pi * r**2 / s**2)) < 1e-12
    # point samples in y (x_averaged only): interior density within 1e-3 for s = h / 6
    s2 = H / 6
    pos2 = lattice(L, s2, 0.3, 0.9)
    fp = cg.fields(snapshot(pos2, rad=r), L, y_grid, dy, H, x_averaged=True)
    assert np.max(np.abs(np.asarray(fp.density)[interior, 0] / (m / s2**2) - 1)) < 1e-3
    # the paper's 2D point grid with h < dx: a coarse lattice is not conserved frame by frame,
    # the binned x-average is
    pos3 = lattice(L, 0.06, 0.33, 0.87, x_off=0.01)
    snap3 = snapshot(pos3, rad=r, n_pad=2048)
    f2 = cg.fields(snap3, L, y_grid, dy, H)
    mass2 = np.asarray(f2.density).sum() * dy * (L / int(round(L / dy)))
    assert abs(mass2 / (m * len(pos3)) - 1) > 0.05
    fb3 = cg.fields(snap3, L, y_grid, dy, H, x_averaged=True, y_binned=True)
    assert abs(np.asarray(fb3.density).sum() * dy * L / (m * len(pos3)) - 1) < 1e-12


def test_a_disk_on_a_cell_edge_or_a_grid_height_keeps_its_mass():
    """A disk exactly on a boundary between two y cells puts half its mass in each (binned),
    and one exactly at a grid height gives the kernel's peak there (point samples), in the
    compiled fields as in the formulas. Lattices hit such heights: (found by the profile test:
    under jit the kernel's branch mask and its value were computed in two fusions, rounded
    differently, and a disk on a cell edge lost or doubled half its mass)."""
    r = 0.0135
    area = np.pi * r**2
    for y in (0.2, 0.28, 0.1 + 6 * 0.03, 0.36, 0.12 + 2 * 0.04):  # cell edges at 0.04 + 0.08 k
        fb = cg.fields(snapshot(np.array([[0.5, y]]), rad=r), LA, YA, DXA, H, x_averaged=True,
                       y_binned=True)
        phi = np.asarray(fb.volume_fraction)[:, 0] * DXA * LA / area  # share of the disk
        k = int(round((y - 0.04) / DXA))  # the cell above the edge
        assert phi.sum() == pytest.approx(1.0, abs=1e-12), (y, phi)
        np.testing.assert_allclose(phi[k : k + 2], 0.5, atol=1e-12, err_msg=str(y))
    for y in (0.16, 0.24, 0.1 + 2 * 0.03, 0.12 + 3 * 0.04):  # grid heights 0.08 k
        fp = cg.fields(snapshot(np.array([[0.5, y]]), rad=r), LA, YA, DXA, H, x_averaged=True)
        phi = np.asarray(fp.volume_fraction)[:, 0]
        k = int(round(y / DXA))
        assert phi[k] == pytest.approx(area * 4 / (np.pi * H * LA), rel=1e-12), (y, phi)


def test_kinetic_stress_of_two_coincident_disks():
    v0, w = np.array([2.0, 0.5]), np.array([0.3, -0.7])
    pos = np.array([[0.5, 0.41], [0.5, 0.41]])
    fl = cg.fields(snapshot(pos, np.stack([v0 + w, v0 - w])), LA, YA, DXA, H)
    rho = np.asarray(fl.density)
    valid = np.asarray(fl.valid)
    assert valid.sum() >= 1
    assert np.max(np.abs(np.asarray(fl.velocity)[valid] - v0)) < 1e-12
    expected = rho[..., None, None] * np.outer(w, w)[None, None]
    assert np.max(np.abs(np.asarray(fl.kinetic_stress) - expected)) < 1e-12 * rho.max()
    p_kin = 0.5 * (expected[..., 0, 0] + expected[..., 1, 1])
    assert np.max(np.abs(np.asarray(fl.pressure) - p_kin)) < 1e-12 * rho.max()
    assert np.asarray(fl.pressure).max() > 0


def test_periodic_image_and_ignored_ground_disks():
    k = 4
    pos = np.array([[LA - 0.001, YA[k]], [0.5 * LA, YA[k]]])
    mobile = np.array([True, False])  # the second is a ground disk: no density
    fl = cg.fields(snapshot(pos, mobile=mobile), LA, YA, DXA, H)
    rho = np.asarray(fl.density)
    m = 500 * np.pi * RBAR**2
    assert rho[k, 0] == pytest.approx(m * float(_kernel(0.001, H)), rel=1e-12)
    assert rho[k, -1] == 0.0  # x = L - dx is 0.079 m away, beyond h
    assert rho.sum() == pytest.approx(rho[k, 0], rel=1e-12)  # ground disk left out


# ----------------------------------------------------------------------------------------------
# contact stress
# ----------------------------------------------------------------------------------------------


def random_contacts(rng, L, n=40, c=60, y=(0.3, 0.7)):
    pos = np.stack([rng.uniform(0, L, n), rng.uniform(*y, n)], axis=1)
    pairs = []
    while len(pairs) < c:
        i, j = rng.integers(0, n, 2)
        d = pos[i] - pos[j]
        d[0] -= L * round(d[0] / L)
        if i != j and np.hypot(*d) < 0.1:
            pairs.append((i, j))
    return pos, pairs


def test_contact_stress_integrates_to_the_virial():
    rng = np.random.default_rng(7)
    pos, pairs = random_contacts(rng, LA)
    f = rng.normal(size=(len(pairs), 2)) * 10
    snap = snapshot(pos, pairs=pairs, forces=f, L=LA)
    virial = np.einsum("ca,cb->ab", f, np.asarray(snap.branch)[: len(pairs)])
    # x-averaged and binned: the discrete integral is the virial to round-off, for any order
    for order in [1, 3, 8]:
        fb = cg.fields(snap, LA, YA, DXA, H, x_averaged=True, y_binned=True, branch_order=order)
        integral = np.asarray(fb.contact_stress).sum(axis=(0, 1)) * DXA * LA
        assert np.max(np.abs(integral - virial)) < 1e-11 * np.abs(virial).max()
    # the paper's 2D point grid, on the fine mesh: a quadrature of the continuous field
    pos, pairs = random_contacts(rng, LF, y=(0.15, 0.4))
    f = rng.normal(size=(len(pairs), 2)) * 10
    snap = snapshot(pos, pairs=pairs, forces=f, L=LF)
    virial = np.einsum("ca,cb->ab", f, np.asarray(snap.branch)[: len(pairs)])
    f2 = cg.fields(snap, LF, YF, DF, H)
    integral2 = np.asarray(f2.contact_stress).sum(axis=(0, 1)) * DF * DF
    assert np.max(np.abs(integral2 - virial)) < 1e-4 * np.abs(virial).max()


def test_repulsive_contacts_give_positive_pressure():
    rng = np.random.default_rng(8)
    pos, pairs = random_contacts(rng, LA)
    snap0 = snapshot(pos, pairs=pairs, L=LA)
    b = np.asarray(snap0.branch)
    nb = np.linalg.norm(b, axis=1, keepdims=True)
    f = 50.0 * b / np.where(nb > 0, nb, 1.0)  # on i, pointing from j to i
    fl = cg.fields(snap0._replace(force=jnp.asarray(f)), LA, YA, DXA, H)
    p = np.asarray(fl.pressure)
    sc = np.asarray(fl.contact_stress)
    assert p.max() > 1e3
    assert p.min() >= 0.0
    # each contact's f (outer) b is positive semi-definite, so is the sum: check eigenvalues
    sym = 0.5 * (sc + np.swapaxes(sc, -1, -2))
    assert np.linalg.eigvalsh(sym).min() > -1e-9 * p.max()
    # flipping the forces to attraction flips the sign
    fl2 = cg.fields(snap0._replace(force=jnp.asarray(-f)), LA, YA, DXA, H)
    np.testing.assert_allclose(np.asarray(fl2.pressure), -p, atol=1e-9 * p.max())


def test_ground_contact_branch_stops_at_the_contact_point():
    r_i, delta = 0.036, 0.002
    ground = np.array([0.4, 0.0])
    xi = ground + np.array([0.03, math.sqrt((RG + r_i - delta) ** 2 - 0.03**2)])
    pos = np.array([xi, ground])
    rad = np.array([r_i, RG])
    mobile = np.array([True, False])
    f = np.array([[4.0, 9.0]])
    bhat = (xi - ground) / np.linalg.norm(xi - ground)
    contact = ground + RG * bhat
    seg = xi - contact
    scale = np.abs(np.outer(f[0], seg)).max() * W0

    def expected(p0):
        return (
            np.outer(f[0], xi - p0)[None, None] * _line_on_grid(p0, xi, LF, YF, DF)[..., None, None]
        )

    want = expected(contact)
    assert np.max(np.abs(expected(ground) - want)) > 0.1 * scale  # a full branch differs
    for order_pairs, force in [([(0, 1)], f), ([(1, 0)], -f)]:  # ground as j, then as i
        snap = snapshot(pos, rad=rad, mobile=mobile, pairs=order_pairs, forces=force)
        fl = cg.fields(snap, LF, YF, DF, H, branch_order=24)
        assert np.max(np.abs(np.asarray(fl.contact_stress) - want)) < 2e-5 * scale
        fb = cg.fields(snap, LF, YF, DF, H, x_averaged=True, y_binned=True)
        integral = np.asarray(fb.contact_stress).sum(axis=(0, 1)) * DF * LF
        assert np.max(np.abs(integral - np.outer(f[0], seg))) < 1e-12 * np.abs(f).max()
    # ground-ground slots carry no stress
    snap_gg = snapshot(
        np.array([[0.2, 0.0], [0.28, 0.0]]),
        mobile=[False, False],
        pairs=[(0, 1)],
        forces=[[5.0, 0.0]],
    )
    assert np.abs(np.asarray(cg.fields(snap_gg, LF, YF, DF, H).contact_stress)).max() == 0


def test_padding_and_inactive_slots_are_ignored():
    rng = np.random.default_rng(9)
    pos, pairs = random_contacts(rng, LA, c=20)
    n = len(pos)
    f = rng.normal(size=(20, 2))
    bonded = (rng.uniform(size=20) < 0.5).astype(float)
    ref = cg.fields(snapshot(pos, pairs=pairs, forces=f, bonded=bonded, L=LA), LA, YA, DXA, H)
    # index N (padding) on either side or both, and an inactive real pair, all with junk
    junk_pairs = pairs + [(n, n), (n, 3), (2, n), (0, 1)]
    junk_f = np.concatenate([f, 1e6 * np.ones((4, 2))])
    junk_b = np.concatenate([bonded, np.ones(4)])
    active = np.concatenate([np.ones(20, bool), [True, True, True, False]])
    snap = snapshot(pos, pairs=junk_pairs, forces=junk_f, bonded=junk_b, L=LA, active=active)
    snap = snap._replace(branch=snap.branch.at[20:24].set(123.0))
    got = cg.fields(snap, LA, YA, DXA, H)
    for name in ["contact_stress", "bond_density", "interaction_density", "bond_fraction"]:
        np.testing.assert_allclose(
            np.asarray(getattr(got, name)), np.asarray(getattr(ref, name)), rtol=0, atol=1e-9
        )
    assert np.abs(np.asarray(ref.contact_stress)).max() > 1.0
    assert np.asarray(ref.bond_density).max() > 1.0


def test_bond_fraction_and_bond_density():
    pos = np.array([[0.4, 0.4], [0.4, 0.48], [0.32, 0.4], [0.4, 0.32], [0.4, 0.0]])
    mobile = np.array([True, True, True, True, False])
    pairs = [(0, 1), (0, 2), (0, 3), (3, 4)]
    bonded = [1.0, 1.0, 0.0, 0.0]  # the ground slot (3, 4) is left out of the statistics
    snap = snapshot(pos, mobile=mobile, pairs=pairs, bonded=bonded, forces=np.ones((4, 2)))
    fb = cg.fields(snap, LF, YF, DF, H, x_averaged=True, y_binned=True)
    assert np.asarray(fb.bond_density).sum() * DF * LF == pytest.approx(2.0, rel=1e-12)
    assert np.asarray(fb.interaction_density).sum() * DF * LF == pytest.approx(3.0, rel=1e-12)
    fl = cg.fields(snap, LF, YF, DF, H)
    bf = np.asarray(fl.bond_fraction)

    def at(x, y):
        return bf[int(round((y - YF[0]) / DF)), int(round(x / DF))]

    assert at(0.4, 0.44) == pytest.approx(1.0)  # only the bonded (0, 1) midpoint is near
    assert at(0.4, 0.36) == pytest.approx(0.0)  # the unbonded (0, 3) midpoint
    assert 0.0 < at(0.384, 0.4) < 1.0  # between bonded (0, 2) and (0, 1), unbonded (0, 3)
    assert at(0.08, 0.4) == 0.0  # no interactions: 0, not NaN


# ----------------------------------------------------------------------------------------------
# gradients, batching, profiles, validation
# ----------------------------------------------------------------------------------------------


def test_fields_are_gradient_safe():
    # disk 0 exactly on a grid point, disk 1 exactly h from one, a contact between 0 and 2
    pos = np.array([[0.4, YA[3]], [0.8 + H, YA[5]], [0.47, YA[3] + 0.02]])
    vel = np.array([[1.0, 0.0], [2.0, 0.5], [0.0, -1.0]])
    base = snapshot(pos, vel, pairs=[(0, 2)], forces=[[3.0, 1.0]])
    n = base.positions.shape[0]

    for kw in [{}, {"x_averaged": True, "y_binned": True}]:

        def loss(p, kw=kw):
            full = base.positions.at[:3].set(p)
            branch = base.branch.at[0].set(p[0] - p[2])
            fl = cg.fields(base._replace(positions=full, branch=branch), LA, YA, DXA, H, **kw)
            return (
                jnp.sum(fl.density)
                + jnp.sum(fl.pressure)
                + jnp.sum(jnp.where(fl.valid, fl.velocity[..., 0], 0.0) ** 2)
            )

        vg = jax.jit(jax.value_and_grad(loss))
        p = jnp.asarray(pos)
        _, g = vg(p)
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), kw
        assert np.abs(g).max() > 0
        # agrees with a central finite difference in a smooth direction
        e = np.zeros_like(pos)
        e[2, 1] = 1.0
        eps = 1e-6
        fd = (float(vg(p + eps * e)[0]) - float(vg(p - eps * e)[0])) / (2 * eps)
        assert float(np.sum(g * e)) == pytest.approx(fd, rel=1e-5)
    assert n == 64


def test_fields_series_and_float32():
    rng = np.random.default_rng(10)
    pos, pairs = random_contacts(rng, LA, c=10)
    snaps = [
        snapshot(
            pos + rng.normal(size=pos.shape) * 0.01,
            rng.normal(size=pos.shape),
            pairs=pairs,
            forces=rng.normal(size=(10, 2)),
            L=LA,
        )
        for _ in range(3)
    ]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *snaps)
    series = cg.fields_series(stacked, LA, YA, DXA, H)
    assert series.stress.shape == (3, len(YA), 20, 2, 2)
    for t, s in enumerate(snaps):
        one = cg.fields(s, LA, YA, DXA, H)
        np.testing.assert_allclose(
            np.asarray(series.pressure[t]), np.asarray(one.pressure), rtol=1e-12, atol=1e-9
        )
    s32 = jax.tree_util.tree_map(
        lambda a: a.astype(jnp.float32) if a.dtype == jnp.float64 else a, snaps[0]
    )
    f32 = cg.fields(s32, LA, YA, DXA, H)
    assert f32.pressure.dtype == jnp.float32
    one = cg.fields(snaps[0], LA, YA, DXA, H)
    np.testing.assert_allclose(
        np.asarray(f32.density),
        np.asarray(one.density),
        rtol=1e-4,
        atol=1e-4 * float(one.density.max()),
    )
    np.testing.assert_allclose(
        np.asarray(f32.pressure),
        np.asarray(one.pressure),
        rtol=1e-3,
        atol=1e-4 * float(np.abs(one.pressure).max()),
    )


def _lucy_x_integral(u, h):
    """int W(sqrt(x^2 + u^2)) dx over the line at offset u (numpy, Gauss-Legendre on each half
    chord [0, a], where the integrand is smooth; the 2D Lucy kernel written out here,
    independent of snowjax.coarse_grain)."""
    u = np.atleast_1d(np.asarray(u, float))
    out = np.zeros_like(u)
    inside = np.abs(u) < h
    a = np.sqrt(h * h - u[inside] ** 2)
    xg, wg = np.polynomial.legendre.leggauss(48)
    x = 0.5 * a[:, None] * (xg[None, :] + 1.0)
    q = np.minimum(np.hypot(x, u[inside, None]) / h, 1.0)
    w = 5 / (np.pi * h**2) * (1 - q) ** 3 * (1 + 3 * q)
    out[inside] = 2.0 * np.sum(0.5 * a[:, None] * wg[None, :] * w, axis=1)
    return out


def test_profiles_statistics_and_flow_height():
    # a square lattice of spacing s = dy / 2 (12 rows at 0.12 + 0.04 m, 40 columns): its rows
    # sit on grid heights (0.16, 0.24, ...) and on cell edges (0.2, 0.28, ...); the volume
    # fraction of the infinite lattice is pi r^2 / s^2 = 0.636
    s, r = 0.04, 0.018
    top = 0.56 + 0.5 * s  # a layer occupying [0.10, 0.58]
    base = lattice(LA, s, 0.12, 0.56, x_off=0.005)
    assert base.shape == (12 * 40, 2)
    phi_lattice = np.pi * r**2 / s**2
    t_n = 5
    shifts = np.linspace(0.0, 0.01, t_n)
    speeds = 2.0 + 0.5 * np.arange(t_n)
    frames = []
    for t in range(t_n):
        p = base + np.array([shifts[t], 0.0])
        frames.append(snapshot(p, np.tile([speeds[t], 0.1], (len(p), 1)), rad=r))
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *frames)
    # independent references for the volume fraction: the 2D point samples (dense numpy
    # evaluation, averaged over columns and frames) and the x-average (the kernel's x integral
    # summed over the rows, nx / L disks per metre in each)
    m = np.full(len(base), 500 * np.pi * r**2)
    dense = np.mean([dense_reference(base + np.array([sh, 0.0]), np.zeros_like(base), m,
                                     np.full(len(base), r), LA, YA, DXA, H)[2].mean(axis=1)
                     for sh in shifts], axis=0)
    rows_y = np.unique(base[:, 1])
    x_avg = np.pi * r**2 * 40 / LA * np.sum(_lucy_x_integral(YA[:, None] - rows_y[None, :], H)
                                             .reshape(len(YA), -1), axis=1)
    for kw, ref in [({}, dense), ({"x_averaged": True}, x_avg)]:
        prof = cg.profiles(stacked, LA, YA, DXA, H, **kw)
        n_valid = np.asarray(prof.n_valid)
        rows = n_valid > 0
        assert rows.sum() >= 5
        # every valid row has all its (x, t) samples here (one layer, shifted in x only), and
        # every sample of frame t has u = speeds[t]: the row mean is exactly their mean
        assert set(n_valid[rows]) == {t_n * (1 if kw else int(round(LA / DXA)))}
        np.testing.assert_allclose(np.asarray(prof.velocity_x)[rows], speeds.mean(), rtol=1e-12)
        assert np.allclose(np.asarray(prof.velocity_y)[rows], 0.1, atol=1e-12)
        assert np.allclose(np.asarray(prof.velocity_y_std)[rows], 0.0, atol=1e-12)
        assert np.all(np.isnan(np.asarray(prof.velocity_x)[~rows]))
        assert np.asarray(prof.flow_height_per_frame).shape == (t_n,)
        assert abs(float(prof.flow_height) - top) < 0.5 * DXA
        assert np.asarray(prof.stress).shape == (len(YA), 2, 2)
        phi = np.asarray(prof.volume_fraction)
        # (point samples of a kernel 2.4 s wide alias the lattice: 0.688 here, not 0.636)
        np.testing.assert_allclose(phi, ref, rtol=1e-10, atol=1e-12, err_msg=str(kw))
    # cells of height dy = 2 s average the aliasing out: the interior cells (every lattice row
    # within h of them present) hold the lattice's exact volume fraction
    prof = cg.profiles(stacked, LA, YA, DXA, H, x_averaged=True, y_binned=True)
    interior = (YA - 0.5 * DXA - H > 0.08) & (YA + 0.5 * DXA + H < 0.60)
    assert interior.sum() == 4
    np.testing.assert_allclose(np.asarray(prof.volume_fraction)[interior], phi_lattice,
                               rtol=1e-12)
    # the particles-only profiles (what a run's file records) are the same sums
    rho_m, phi_m = cg.mass_profiles(stacked, LA, YA, DXA, H, x_averaged=True, y_binned=True)
    np.testing.assert_allclose(np.asarray(phi_m), np.asarray(prof.volume_fraction), rtol=1e-12,
                               atol=0.0)
    np.testing.assert_allclose(np.asarray(rho_m), np.asarray(prof.density), rtol=1e-12, atol=0.0)
    assert np.asarray(rho_m)[interior].min() > 0
    np.testing.assert_allclose(np.asarray(prof.velocity_x)[np.asarray(prof.n_valid) > 0],
                               speeds.mean(), rtol=1e-12)
    # with every (x, t) sample equally valid the std is that of the frame speeds
    prof = cg.profiles(stacked, LA, YA, DXA, H, x_averaged=True)
    inner = (YA > 0.2) & (YA < 0.5)
    np.testing.assert_allclose(np.asarray(prof.velocity_x)[inner], speeds.mean(), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(prof.velocity_x_std)[inner], speeds.std(), rtol=1e-12)
    np.testing.assert_allclose(
        np.asarray(prof.velocity_x_mass_weighted)[inner], speeds.mean(), rtol=1e-12
    )
    # one saltating disk far above the layer does not move the flow height
    salt = [f._replace(positions=f.positions.at[0].set(jnp.array([0.3, 0.9]))) for f in frames]
    stacked_s = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *salt)
    prof_s = cg.profiles(stacked_s, LA, YA, DXA, H, x_averaged=True)
    assert float(prof_s.flow_height) == pytest.approx(float(prof.flow_height), abs=1e-12)
    assert np.asarray(prof_s.density)[np.argmin(np.abs(YA - 0.9))] > 0


def test_contact_stress_of_a_loaded_column():
    """A vertical chain pressed together: x-averaged sigma_yy = F / L between its ends."""
    ys = 0.06 + 0.08 * np.arange(6)
    pos = np.stack([np.full(6, 0.4), ys], axis=1)
    pairs = [(k + 1, k) for k in range(5)]
    f = np.tile([0.0, 100.0], (5, 1))  # on the upper disk, pushing it up: compression
    fl = cg.fields(
        snapshot(pos, pairs=pairs, forces=f), LF, YF, DF, H, x_averaged=True, y_binned=True
    )
    sc = np.asarray(fl.contact_stress)[:, 0]
    mid = (YF > ys[0] + H) & (YF < ys[-1] - H)
    np.testing.assert_allclose(sc[mid, 1, 1], 100.0 / LF, rtol=1e-3)  # Gauss-Legendre, order 8
    p = np.asarray(fl.pressure)[:, 0]
    np.testing.assert_allclose(p[mid], 50.0 / LF, rtol=1e-3)
    assert np.abs(sc[:, 0, :]).max() == 0.0
    # the column integral of sigma_yy is the virial: 5 contacts x 100 N x 0.08 m
    assert sc[:, 1, 1].sum() * DF * LF == pytest.approx(5 * 100.0 * 0.08, rel=1e-12)


def test_invalid_grids_are_rejected_with_the_values():
    snap = snapshot(np.array([[0.1, 0.2]]))
    with pytest.raises(ValueError, match="uniformly spaced"):
        cg.fields(snap, 3.2, np.array([0.0, 0.1, 0.3]), DXA, H)
    with pytest.raises(ValueError, match="whole number of columns"):
        cg.fields(snap, 3.2, YA, 0.07, H)
    with pytest.raises(ValueError, match="y_binned"):
        cg.fields(snap, 3.2, YA, DXA, H, y_binned=True)
    with pytest.raises(ValueError, match="half the period"):
        cg.fields(snap, 0.08, YA, 0.08, H)


def test_default_grid_is_the_papers():
    y_grid, dx, h = cg.default_grid(3.52, 0.04)
    assert len(y_grid) == 45 and int(round(3.2 / dx)) == 40
    assert dx == pytest.approx(0.08) and h == pytest.approx(0.048)
    assert y_grid[0] == 0.0 and y_grid[-1] == pytest.approx(3.52)
