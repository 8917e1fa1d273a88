"""Coarse-graining of DEM snapshots into continuum fields and depth profiles (paper Eq 2).

A 2D Lucy kernel of width ``h`` [m] is evaluated on a grid periodic in x (period ``L`` [m]);
the fields are averaged over x and over the frames to give profiles in y, with the standard
deviation over the (x, t) samples as the error bar. SI units, per metre of depth; stresses
compression positive, ``stress[..., a, b] = sigma_ab``. The equations: docs/MODEL.md §10; the
modes, accuracy and conservation properties: docs/NOTES.md §1; timings: docs/PERFORMANCE.md.

Example::

    y_grid, dx, h = default_grid(height=3.52, r_bar=0.04)
    prof = profiles(snapshots, L=3.2, y_grid=y_grid, dx=dx, h=h)
    prof.velocity_x, prof.velocity_x_std, prof.flow_height
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "DEFAULT_BRANCH_ORDER",
    "Snapshot",
    "Fields",
    "Profiles",
    "lucy_kernel",
    "lucy_kernel_x_averaged",
    "lucy_line_integral",
    "default_grid",
    "fields",
    "fields_series",
    "profiles",
    "mass_profiles",
]

DEFAULT_BRANCH_ORDER = 8
"""Gauss-Legendre order of the line integral along each branch (accuracy: docs/NOTES.md §1)."""

_FLOW_BODY_PHI = 0.1  # rows with x-mean volume fraction above this define the flow body


# ----------------------------------------------------------------------------------------------
# Types
# ----------------------------------------------------------------------------------------------


class Snapshot(NamedTuple):
    """One recorded frame (or a stack of frames with a leading time axis [T, ...]).

    positions [N, 2] m (x wrapped or not: only x modulo L matters); velocities [N, 2] m s-1;
    masses [N] kg (per metre of depth); radii [N] m; mobile [N] bool (False for fixed ground
    disks); pair_i, pair_j [C] int, indices into the particles, padding slots hold N;
    force [C, 2] N, force on disk i from disk j; branch [C, 2] m, ``x_i - x_j`` with the
    minimum image in x applied; active [C] bool, a contact or a bond exists;
    bonded [C] float in [0, 1] (1 = bonded).
    """

    positions: Any
    velocities: Any
    masses: Any
    radii: Any
    mobile: Any
    pair_i: Any
    pair_j: Any
    force: Any
    branch: Any
    active: Any
    bonded: Any


class Fields(NamedTuple):
    """Coarse-grained fields of one frame on the grid [ny, nx] (nx = 1 in x-averaged modes).

    A leading [T] axis is added by :func:`fields_series`.

    density [ny, nx] kg m-3; momentum [ny, nx, 2] kg m-2 s-1; velocity [ny, nx, 2] m s-1 (NaN
    where not valid); valid [ny, nx] bool; volume_fraction [ny, nx] 1;
    contact_stress, kinetic_stress, stress [ny, nx, 2, 2] Pa (compression positive,
    ``stress[..., a, b] = sigma_ab``); pressure [ny, nx] Pa (trace / 2 of ``stress``);
    bond_density, interaction_density [ny, nx] m-2; bond_fraction [ny, nx] 1.
    """

    density: Any
    momentum: Any
    velocity: Any
    valid: Any
    volume_fraction: Any
    contact_stress: Any
    kinetic_stress: Any
    stress: Any
    pressure: Any
    bond_density: Any
    interaction_density: Any
    bond_fraction: Any


class Profiles(NamedTuple):
    """Depth profiles on the heights ``y`` [ny] m, averaged over x and over the frames.

    Velocity over the valid (x, t) samples only: velocity_x, velocity_x_std, velocity_y,
    velocity_y_std [ny] m s-1 (mean and population std; NaN where a row has none; in the
    x-averaged modes the std is over the frames only); n_valid [ny] int;
    velocity_x_mass_weighted [ny] m s-1, ``sum j_x / sum rho`` (NaN where that is 0).
    Plain means over every sample (zero where empty): density [ny] kg m-3; volume_fraction
    [ny] 1; contact_stress, kinetic_stress, stress [ny, 2, 2] Pa; pressure, contact_pressure,
    kinetic_pressure [ny] Pa; bond_density, interaction_density [ny] m-2; bond_fraction [ny]
    1, mean bond density over mean interaction density (0 where there is none).
    flow_height [] m, the mean of flow_height_per_frame [T] m over its finite frames
    (docs/MODEL.md §10).
    """

    y: Any
    velocity_x: Any
    velocity_x_std: Any
    velocity_y: Any
    velocity_y_std: Any
    n_valid: Any
    velocity_x_mass_weighted: Any
    density: Any
    volume_fraction: Any
    contact_stress: Any
    kinetic_stress: Any
    stress: Any
    pressure: Any
    contact_pressure: Any
    kinetic_pressure: Any
    bond_density: Any
    interaction_density: Any
    bond_fraction: Any
    flow_height: Any
    flow_height_per_frame: Any


class _Spec(NamedTuple):
    """Static (hashable) grid and method configuration; changing it recompiles."""

    L: float
    nx: int
    y0: float
    dy: float
    ny: int
    h: float
    x_averaged: bool
    y_binned: bool
    order: int
    density_threshold: float

    @property
    def dx(self) -> float:
        return self.L / self.nx


# ----------------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------------


def lucy_kernel(r, h):
    """2D Lucy kernel ``W(r) = 5/(pi h^2) (1 - 6 q^2 + 8 q^3 - 3 q^4)``, ``q = r/h <= 1``.

    Equal to ``5/(pi h^2) (1 - q)^3 (1 + 3 q)``; integrates to 1 over the plane; zero for
    ``r >= h``. r [...] m (distances, >= 0), h [] m -> W [...] m-2. NaN-free with finite
    gradients everywhere, including r = 0 and r > h.
    """
    q = jnp.minimum(jnp.abs(r) / h, 1.0)
    return 5.0 / (jnp.pi * h**2) * (1.0 - q) ** 3 * (1.0 + 3.0 * q)


def _lucy_r2(r2, h):
    """Lucy kernel from the squared distance r2 [...] m2; gradient-safe at r2 = 0."""
    q2 = r2 / h**2
    inside = q2 < 1.0
    q2s = jnp.where(inside & (q2 > 0.0), q2, 1.0)
    q = jnp.where(inside & (q2 > 0.0), jnp.sqrt(q2s), 0.0)
    q2 = jnp.where(inside, q2, 1.0)
    w = 1.0 - 6.0 * q2 + 8.0 * q2 * q - 3.0 * q2 * q2
    return jnp.where(inside, 5.0 / (jnp.pi * h**2) * w, 0.0)


def _wbar_parts(c):
    """Value and derivative of the unit x-averaged kernel ``B(c) = int w(sqrt(t^2+c^2)) dt``.

    ``w`` is the Lucy kernel with h = 1 (times 5/pi), c = |dy| / h in [0, 1). Closed form:
    ``B = 5/pi (-6a + 10a^3 - 16/5 a^5 + 6 c^4 atanh(a))``, a = sqrt(1 - c^2),
    ``dB/dc = 5/pi (-8 c a^3 - 24 c^3 a + 24 c^3 atanh(a))``, with
    ``atanh(a) = log(1 + a) - log(c)`` (finite for c > 0). B(0) = 4/pi, B(1) = 0.
    """
    inside = (c > 0.0) & (c < 1.0)
    cs = jnp.where(inside, c, 0.5)
    a = jnp.sqrt(1.0 - cs * cs)
    at = jnp.log1p(a) - jnp.log(cs)
    val = 5.0 / jnp.pi * (-6.0 * a + 10.0 * a**3 - 3.2 * a**5 + 6.0 * cs**4 * at)
    der = 5.0 / jnp.pi * (-8.0 * cs * a**3 - 24.0 * cs**3 * a + 24.0 * cs**3 * at)
    val = jnp.where(inside, val, jnp.where(c <= 0.0, 4.0 / jnp.pi, 0.0))
    der = jnp.where(inside, der, 0.0)
    return val, der


@jax.custom_jvp
def _wbar_unit(s):
    """Unit x-integrated Lucy kernel (h = 1), even in s, support |s| < 1, integral 1."""
    return _wbar_parts(jnp.abs(s))[0]


@_wbar_unit.defjvp
def _wbar_unit_jvp(primals, tangents):
    (s,), (ds,) = primals, tangents
    val, der = _wbar_parts(jnp.abs(s))
    return val, jnp.sign(s) * der * ds


@jax.custom_jvp
def _wbar_cumulative(s):
    """``G(s) = int_{-inf}^s wbar_unit``: 0 for s <= -1, 1/2 at 0, 1 for s >= 1.

    Closed form for 0 <= c = |s| < 1 (derived with sympy):
    ``H(c) = (asin c + c a (3 - 16/3 c^2 - 8/3 c^4) + 6 c^5 atanh(a)) / pi`` and
    ``G(s) = 1/2 + sign(s) H(|s|)``. The JVP is ``wbar_unit(s)``.
    """
    c = jnp.minimum(jnp.abs(s), 1.0)
    inside = (c > 0.0) & (c < 1.0)
    cs = jnp.where(inside, c, 0.5)
    a = jnp.sqrt(1.0 - cs * cs)
    at = jnp.log1p(a) - jnp.log(cs)
    hh = (
        jnp.arcsin(cs) + cs * a * (3.0 - 16.0 / 3.0 * cs**2 - 8.0 / 3.0 * cs**4) + 6.0 * cs**5 * at
    ) / jnp.pi
    # outside (0, 1), H is 0 (c = 0) or 1/2 (c >= 1); choose by c < 1/2, not by c <= 0: under
    # jit the mask and this choice can come from two fusions that round s differently, and a
    # disk on a cell edge (c ~ 1e-17 classed as outside) then lost or doubled half its mass
    hh = jnp.where(inside, hh, jnp.where(c < 0.5, 0.0, 0.5))
    return 0.5 + jnp.sign(s) * hh


@_wbar_cumulative.defjvp
def _wbar_cumulative_jvp(primals, tangents):
    (s,), (ds,) = primals, tangents
    return _wbar_cumulative(s), _wbar_unit(s) * ds


def lucy_kernel_x_averaged(dy, h, L):
    """Exact x-average over the period of the 2D Lucy kernel, ``(1/L) int W(x, dy) dx``.

    dy [...] m (height offset), h [] m, L [] m (period, > 2h) -> Wbar [...] m-2.
    ``int Wbar(dy) d(dy) = 1/L``; ``Wbar(0) = 4 / (pi h L)``; zero for |dy| >= h. Closed form
    (see ``_wbar_parts``), gradient-safe (custom JVP with the analytic derivative).
    """
    return _wbar_unit(dy / h) / (h * L)


def _lucy_cell_averaged(y_lo, y_hi, yp, h, L):
    """Cell average of Wbar over [y_lo, y_hi] for a source at height yp: m-2, sums exactly."""
    mass = _wbar_cumulative((y_hi - yp) / h) - _wbar_cumulative((y_lo - yp) / h)
    return mass / (L * (y_hi - y_lo))


def lucy_line_integral(p0, p1, g, h):
    """Closed-form ``int_0^1 W(|p0 + s (p1 - p0) - g|) ds`` for the 2D Lucy kernel.

    p0, p1 [..., 2] m (segment ends), g [..., 2] m (evaluation point), same rank; h [] m ->
    [...] m-2. With t the coordinate along the segment and d the distance of g from its line,
    ``int W dt = 5/(pi h) [F(T)]`` over the part inside the support, T = t/h, D = d/h, with
    ``F(T) = T - 6(T^3/3 + D^2 T) + 8 I3(T) - 3(T^5/5 + 2 D^2 T^3/3 + D^4 T)`` and
    ``I3 = T (2T^2 + 5D^2) rho / 8 + 3/8 D^4 asinh(T/D)``, rho = sqrt(T^2 + D^2). Used as the
    reference for the Gauss-Legendre quadrature; exact for any segment length (a zero-length
    segment gives W at the point). No periodic images: pass g at the image you want.
    """
    seg = p1 - p0
    ell2 = jnp.sum(seg * seg, axis=-1)
    degenerate = ell2 <= (1e-12 * h) ** 2
    ell = jnp.sqrt(jnp.where(degenerate, 1.0, ell2))
    e = seg / ell[..., None]
    rel = p0 - g
    t0 = jnp.sum(rel * e, axis=-1) / h
    t1 = t0 + ell / h
    d2 = jnp.maximum(jnp.sum(rel * rel, axis=-1) / h**2 - t0 * t0, 0.0)
    a2 = 1.0 - d2
    hit = a2 > 0.0
    a = jnp.sqrt(jnp.where(hit, a2, 1.0))
    lo = jnp.clip(t0, -a, a)
    hi = jnp.clip(t1, -a, a)
    dpos = d2 > 0.0
    d = jnp.sqrt(jnp.where(dpos, d2, 1.0))

    def prim(t):
        rho2 = t * t + d2
        rho = jnp.sqrt(jnp.where(rho2 > 0.0, rho2, 1.0))
        rho = jnp.where(rho2 > 0.0, rho, 0.0)
        log_term = jnp.where(dpos, d2 * d2 * jnp.arcsinh(t / d), 0.0)
        i3 = t * (2.0 * t * t + 5.0 * d2) * rho / 8.0 + 3.0 / 8.0 * log_term
        return (
            t
            - 6.0 * (t**3 / 3.0 + d2 * t)
            + 8.0 * i3
            - 3.0 * (t**5 / 5.0 + 2.0 * d2 * t**3 / 3.0 + d2 * d2 * t)
        )

    integral = jnp.where(hit, 5.0 / (jnp.pi * h) * (prim(hi) - prim(lo)), 0.0)
    rel_sq = jnp.sum(rel * rel, axis=-1)
    return jnp.where(degenerate, _lucy_r2(rel_sq, h), integral / ell)


def _gauss_legendre_01(order: int):
    """Gauss-Legendre nodes and weights on [0, 1] (weights sum to 1), numpy float64."""
    x, w = np.polynomial.legendre.leggauss(order)
    return 0.5 * (x + 1.0), 0.5 * w


# ----------------------------------------------------------------------------------------------
# Grid, stencils and scatter
# ----------------------------------------------------------------------------------------------


def default_grid(height: float, r_bar: float = 0.04):
    """The paper's grid: heights ``y_k = k * 2 r_bar`` from 0 up to at least ``height``.

    height [] m, r_bar [] m (mean radius) -> (y_grid [ny] m, dx = 2 r_bar m, h = 1.2 r_bar m).
    For L = 3.2 m, r_bar = 0.04 m, height = 3.52 m: 45 rows x 40 columns.
    """
    dy = 2.0 * r_bar
    ny = int(math.ceil(height / dy - 1e-9)) + 1
    return np.arange(ny) * dy, dy, 1.2 * r_bar


def _make_spec(L, y_grid, dx, h, x_averaged, y_binned, order, density_threshold) -> _Spec:
    """Validate the grid and method arguments (concrete values) and freeze them."""
    L = float(L)
    h = float(h)
    dx = float(dx)
    y = np.asarray(y_grid, dtype=np.float64)
    if y.ndim != 1 or y.size < 2:
        raise ValueError(f"y_grid must be a 1D array of at least 2 heights, got shape {y.shape}")
    diffs = np.diff(y)
    dy = float(diffs.mean())
    if dy <= 0.0 or not np.allclose(diffs, dy, rtol=1e-9, atol=0.0):
        raise ValueError(
            f"y_grid must be increasing and uniformly spaced; got spacings from "
            f"{diffs.min()} to {diffs.max()} m"
        )
    if not (L > 0.0 and h > 0.0 and dx > 0.0):
        raise ValueError(f"L, dx and h must be positive; got L={L}, dx={dx}, h={h}")
    if not 2.0 * h < L:
        raise ValueError(f"kernel width h={h} m must be below half the period L={L} m")
    nx = int(round(L / dx))
    if nx < 1 or abs(nx * dx - L) > 1e-6 * L:
        raise ValueError(
            f"the period L={L} m must be a whole number of columns dx={dx} m (L/dx={L / dx})"
        )
    if y_binned and not x_averaged:
        raise ValueError("y_binned=True is only available with x_averaged=True")
    order = int(order)
    if order < 1:
        raise ValueError(f"branch_order must be a positive integer, got {order}")
    if not density_threshold >= 0.0:
        raise ValueError(f"density_threshold must be >= 0, got {density_threshold}")
    return _Spec(
        L=L,
        nx=nx,
        y0=float(y[0]),
        dy=dy,
        ny=int(y.size),
        h=h,
        x_averaged=bool(x_averaged),
        y_binned=bool(y_binned),
        order=order,
        density_threshold=float(density_threshold),
    )


def _stencil(points, spec: _Spec):
    """Grid cells touched by the kernels centred at ``points`` [M, 2] m.

    Returns flat indices [M, S] into the [ny * nx] grid (``ny * nx`` for points off the grid,
    a dump slot) and kernel values [M, S] m-2. S is fixed by h and the spacings:
    ``floor(2h/dy) + 1`` rows (one more for cells in ``y_binned`` mode) times
    ``floor(2h/dx) + 1`` columns (1 in x-averaged modes). Columns wrap with the period.
    """
    h, dy, y0, ny, nx = spec.h, spec.dy, spec.y0, spec.ny, spec.nx
    dtype = points.dtype
    yp = points[:, 1]
    if spec.y_binned:
        n_y = int(math.floor(2.0 * h / dy)) + 2
        k0 = jnp.ceil((yp - h - y0) / dy - 0.5)
    else:
        n_y = int(math.floor(2.0 * h / dy)) + 1
        k0 = jnp.ceil((yp - h - y0) / dy)
    k0 = jax.lax.stop_gradient(k0).astype(jnp.int32)
    ky = k0[:, None] + jnp.arange(n_y, dtype=jnp.int32)[None, :]  # [M, n_y]
    gy = y0 + ky.astype(dtype) * dy
    on_grid = (ky >= 0) & (ky < ny)

    if spec.x_averaged:
        if spec.y_binned:
            w = _lucy_cell_averaged(gy - 0.5 * dy, gy + 0.5 * dy, yp[:, None], h, spec.L)
        else:
            w = lucy_kernel_x_averaged(yp[:, None] - gy, h, spec.L)
        flat = jnp.where(on_grid, ky, ny * nx)
        return flat, w

    dx = spec.dx
    xp = points[:, 0]
    n_x = int(math.floor(2.0 * h / dx)) + 1
    l0 = jax.lax.stop_gradient(jnp.ceil((xp - h) / dx)).astype(jnp.int32)
    lx = l0[:, None] + jnp.arange(n_x, dtype=jnp.int32)[None, :]  # [M, n_x], unwrapped
    gx = lx.astype(dtype) * dx
    ddy = yp[:, None] - gy
    ddx = xp[:, None] - gx
    r2 = ddy[:, :, None] ** 2 + ddx[:, None, :] ** 2  # [M, n_y, n_x]
    w = _lucy_r2(r2, h)
    col = jnp.mod(lx, nx)
    flat = jnp.where(on_grid[:, :, None], ky[:, :, None] * nx + col[:, None, :], ny * nx)
    m = points.shape[0]
    return flat.reshape(m, n_y * n_x), w.reshape(m, n_y * n_x)


def _scatter(flat, payload, spec: _Spec):
    """Sum payload [M, S, P] into the grid at flat [M, S] -> [ny, nx_eff, P]."""
    nxe = 1 if spec.x_averaged else spec.nx
    size = spec.ny * nxe
    p = payload.shape[-1]
    out = jnp.zeros((size + 1, p), payload.dtype)
    out = out.at[flat.reshape(-1)].add(payload.reshape(-1, p))
    return out[:size].reshape(spec.ny, nxe, p)


def _kernel_peak(spec: _Spec, dtype):
    if not spec.x_averaged:
        return 5.0 / (math.pi * spec.h**2)
    if not spec.y_binned:
        return 4.0 / (math.pi * spec.h * spec.L)
    half = jnp.asarray(0.5 * spec.dy / spec.h, dtype)
    return (_wbar_cumulative(half) - _wbar_cumulative(-half)) / (spec.L * spec.dy)


# ----------------------------------------------------------------------------------------------
# Fields of one frame
# ----------------------------------------------------------------------------------------------


def _particles(snap: Snapshot, spec: _Spec):
    """The mobile disks' kernel sums of one frame: (flat [N, S] grid cells, m_w [N, S] their
    mass-weighted kernel values, [ny, nx_eff, 4] density, momentum x and y, volume fraction)."""
    pos = jnp.asarray(snap.positions)
    dtype = pos.dtype
    vel = jnp.asarray(snap.velocities, dtype)
    mass = jnp.asarray(snap.masses, dtype)
    rad = jnp.asarray(snap.radii, dtype)
    mobile = jnp.asarray(snap.mobile, bool)
    flat_p, w_p = _stencil(pos, spec)  # [N, S]
    w_p = w_p * mobile[:, None].astype(dtype)
    m_w = mass[:, None] * w_p
    payload = jnp.stack(
        [m_w, m_w * vel[:, None, 0], m_w * vel[:, None, 1], (jnp.pi * rad**2)[:, None] * w_p],
        axis=-1,
    )
    return flat_p, m_w, _scatter(flat_p, payload, spec)


def _fields(snap: Snapshot, spec: _Spec) -> Fields:
    pos = jnp.asarray(snap.positions)
    dtype = pos.dtype
    vel = jnp.asarray(snap.velocities, dtype)
    mass = jnp.asarray(snap.masses, dtype)
    rad = jnp.asarray(snap.radii, dtype)
    mobile = jnp.asarray(snap.mobile, bool)
    n = pos.shape[0]
    nxe = 1 if spec.x_averaged else spec.nx

    # --- particles: density, momentum, volume fraction --------------------------------------
    flat_p, m_w, g = _particles(snap, spec)
    rho, mom, phi = g[..., 0], g[..., 1:3], g[..., 3]

    n_mob = jnp.sum(mobile)
    m_bar = jnp.sum(jnp.where(mobile, mass, 0.0)) / jnp.maximum(n_mob, 1).astype(dtype)
    threshold = spec.density_threshold * m_bar * _kernel_peak(spec, dtype)
    valid = (rho > threshold) & (rho > 0.0)
    pos_rho = rho > 0.0
    rho_safe = jnp.where(pos_rho, rho, 1.0)
    u_all = jnp.where(pos_rho[..., None], mom / rho_safe[..., None], 0.0)  # for v' only
    velocity = jnp.where(valid[..., None], u_all, jnp.nan)

    # --- kinetic stress with v' = v_i - u(grid point) ------------------------------------------
    u_flat = jnp.concatenate([u_all.reshape(-1, 2), jnp.zeros((1, 2), dtype)], axis=0)
    vprime = vel[:, None, :] - u_flat[flat_p]  # [N, S, 2]
    kin = _scatter(
        flat_p,
        jnp.stack(
            [
                m_w * vprime[..., 0] ** 2,
                m_w * vprime[..., 0] * vprime[..., 1],
                m_w * vprime[..., 1] ** 2,
            ],
            axis=-1,
        ),
        spec,
    )
    kinetic_stress = jnp.stack(
        [jnp.stack([kin[..., 0], kin[..., 1]], -1), jnp.stack([kin[..., 1], kin[..., 2]], -1)],
        axis=-2,
    )

    # --- contacts ------------------------------------------------------------------------------
    pi_ = jnp.asarray(snap.pair_i)
    pj_ = jnp.asarray(snap.pair_j)
    real = jnp.asarray(snap.active, bool) & (pi_ >= 0) & (pi_ < n) & (pj_ >= 0) & (pj_ < n)
    i = jnp.where(real, pi_, 0)
    j = jnp.where(real, pj_, 0)
    mob_i = mobile[i]
    mob_j = mobile[j]
    use = real & (mob_i | mob_j)
    use_f = use.astype(dtype)
    b = jnp.asarray(snap.branch, dtype)
    f = jnp.asarray(snap.force, dtype) * use_f[:, None]
    bl2 = jnp.sum(b * b, axis=-1)
    bl = jnp.sqrt(jnp.where(bl2 > 0.0, bl2, 1.0))
    bhat = jnp.where((bl2 > 0.0)[:, None], b / bl[:, None], 0.0)
    cut_i = jnp.where(mob_i, 0.0, rad[i])  # ground disk i: stop at its surface
    cut_j = jnp.where(mob_j, 0.0, rad[j])
    xi = pos[i]
    p1 = xi - cut_i[:, None] * bhat
    p0 = xi - b + cut_j[:, None] * bhat
    seg = p1 - p0  # [C, 2]
    tens = f[:, :, None] * seg[:, None, :]  # [C, 2, 2], sigma_ab = f_a seg_b

    nodes, weights = _gauss_legendre_01(spec.order)
    nodes = jnp.asarray(nodes, dtype)
    weights = jnp.asarray(weights, dtype)
    c = b.shape[0]
    q = spec.order
    qpts = p0[:, None, :] + nodes[None, :, None] * seg[:, None, :]  # [C, Q, 2]
    flat_q, w_q = _stencil(qpts.reshape(c * q, 2), spec)  # [C*Q, S]
    s = flat_q.shape[-1]
    wq = (w_q.reshape(c, q, s) * weights[None, :, None]).reshape(c * q, s)
    tens_q = jnp.broadcast_to(tens.reshape(c, 1, 4), (c, q, 4)).reshape(c * q, 1, 4)
    con = _scatter(flat_q, wq[:, :, None] * tens_q, spec)
    contact_stress = con.reshape(spec.ny, nxe, 2, 2)

    # --- bonds at the branch midpoint (mobile-mobile slots only) ------------------------------
    mm = (real & mob_i & mob_j).astype(dtype)
    mid = 0.5 * (p0 + p1)
    flat_m, w_m = _stencil(mid, spec)
    w_m = w_m * mm[:, None]
    bond_w = jnp.asarray(snap.bonded, dtype)[:, None] * w_m
    bd = _scatter(flat_m, jnp.stack([bond_w, w_m], axis=-1), spec)
    bond_density, inter = bd[..., 0], bd[..., 1]
    has = inter > 0.0
    bond_fraction = jnp.where(has, bond_density / jnp.where(has, inter, 1.0), 0.0)

    stress = contact_stress + kinetic_stress
    pressure = 0.5 * (stress[..., 0, 0] + stress[..., 1, 1])
    return Fields(
        density=rho,
        momentum=mom,
        velocity=velocity,
        valid=valid,
        volume_fraction=phi,
        contact_stress=contact_stress,
        kinetic_stress=kinetic_stress,
        stress=stress,
        pressure=pressure,
        bond_density=bond_density,
        interaction_density=inter,
        bond_fraction=bond_fraction,
    )


_fields_jit = jax.jit(_fields, static_argnames=("spec",))


@partial(jax.jit, static_argnames=("spec", "batch_size"))
def _fields_series(snaps: Snapshot, spec: _Spec, batch_size: int | None) -> Fields:
    return jax.lax.map(partial(_fields, spec=spec), snaps, batch_size=batch_size)


def fields(
    snapshot: Snapshot,
    L: float,
    y_grid,
    dx: float,
    h: float,
    *,
    x_averaged: bool = False,
    y_binned: bool = False,
    branch_order: int = DEFAULT_BRANCH_ORDER,
    density_threshold: float = 1e-3,
) -> Fields:
    """Coarse-grained fields of one frame (jit-compiled; grid arguments are static).

    snapshot: :class:`Snapshot` of one frame. L [] m, period in x. y_grid [ny] m, uniformly
    spaced heights (concrete). dx [] m, column spacing (L must be a whole number of columns;
    columns at x_l = l dx, l = 0..nx-1). h [] m, kernel width (< L/2).
    x_averaged: use the exact x-average of the kernel (fields [ny, 1]); y_binned: also average
    over each y cell (exact discrete conservation; needs x_averaged). branch_order:
    Gauss-Legendre points per branch. density_threshold: relative density below which the
    velocity is NaN (docs/MODEL.md §10). Returns :class:`Fields` [ny, nx, ...].
    """
    spec = _make_spec(L, y_grid, dx, h, x_averaged, y_binned, branch_order, density_threshold)
    return _fields_jit(snapshot, spec=spec)


def fields_series(
    snapshots: Snapshot,
    L: float,
    y_grid,
    dx: float,
    h: float,
    *,
    x_averaged: bool = False,
    y_binned: bool = False,
    branch_order: int = DEFAULT_BRANCH_ORDER,
    density_threshold: float = 1e-3,
    batch_size: int | None = None,
) -> Fields:
    """:func:`fields` for frames stacked on a leading axis [T, ...] -> :class:`Fields` [T, ...].

    Frames are processed one by one with ``jax.lax.map`` (``batch_size`` frames at a time
    under ``vmap`` if given), so memory stays that of one frame plus the outputs.
    """
    spec = _make_spec(L, y_grid, dx, h, x_averaged, y_binned, branch_order, density_threshold)
    return _fields_series(snapshots, spec=spec, batch_size=batch_size)


# ----------------------------------------------------------------------------------------------
# Profiles
# ----------------------------------------------------------------------------------------------


def _flow_height(phi_bar, y):
    """Per-frame flow height from an x-mean volume-fraction profile phi_bar [ny] (MODEL.md §10)."""
    body = phi_bar > _FLOW_BODY_PHI
    phi_ref = jnp.nanmedian(jnp.where(body, phi_bar, jnp.nan))
    half = 0.5 * phi_ref
    ny = phi_bar.shape[0]
    k = jnp.arange(ny)
    above = phi_bar >= half
    ks = jnp.max(jnp.where(above, k, -1))
    ok = jnp.any(body) & (ks >= 0)
    ks = jnp.maximum(ks, 0)
    kn = jnp.minimum(ks + 1, ny - 1)
    p_s, p_n = phi_bar[ks], phi_bar[kn]
    drop = p_s - p_n
    has_next = (ks + 1 < ny) & (drop > 0.0)
    frac = jnp.where(has_next, (p_s - half) / jnp.where(has_next, drop, 1.0), 0.0)
    dy = y[1] - y[0]
    return jnp.where(ok, y[ks] + frac * dy, jnp.nan)


@partial(jax.jit, static_argnames=("spec", "batch_size"))
def _profiles(snaps: Snapshot, spec: _Spec, batch_size: int | None) -> Profiles:
    fl = jax.lax.map(partial(_fields, spec=spec), snaps, batch_size=batch_size)
    dtype = fl.density.dtype
    y = spec.y0 + jnp.arange(spec.ny, dtype=dtype) * spec.dy
    t, nxe = fl.density.shape[0], fl.density.shape[2]
    n_all = t * nxe

    def mean_all(a):
        return jnp.sum(a, axis=(0, 2)) / n_all

    valid = fl.valid
    n_valid = jnp.sum(valid, axis=(0, 2))
    nv = jnp.maximum(n_valid, 1).astype(dtype)
    has = n_valid > 0

    def vstats(comp):
        u = jnp.where(valid, fl.velocity[..., comp], 0.0)
        mean = jnp.sum(u, axis=(0, 2)) / nv
        dev = jnp.where(valid, fl.velocity[..., comp] - mean[None, :, None], 0.0)
        var = jnp.sum(dev * dev, axis=(0, 2)) / nv
        return jnp.where(has, mean, jnp.nan), jnp.where(has, jnp.sqrt(var), jnp.nan)

    ux, ux_std = vstats(0)
    uy, uy_std = vstats(1)
    rho_sum = jnp.sum(fl.density, axis=(0, 2))
    jx_sum = jnp.sum(fl.momentum[..., 0], axis=(0, 2))
    rpos = rho_sum > 0.0
    ux_mw = jnp.where(rpos, jx_sum / jnp.where(rpos, rho_sum, 1.0), jnp.nan)

    sc = mean_all(fl.contact_stress)
    sk = mean_all(fl.kinetic_stress)
    st = sc + sk
    bond = mean_all(fl.bond_density)
    inter = mean_all(fl.interaction_density)
    hasi = inter > 0.0

    def trace_half(s):
        return 0.5 * (s[..., 0, 0] + s[..., 1, 1])

    phi_bar_t = jnp.mean(fl.volume_fraction, axis=2)  # [T, ny]
    hf = jax.vmap(_flow_height, in_axes=(0, None))(phi_bar_t, y)
    return Profiles(
        y=y,
        velocity_x=ux,
        velocity_x_std=ux_std,
        velocity_y=uy,
        velocity_y_std=uy_std,
        n_valid=n_valid,
        velocity_x_mass_weighted=ux_mw,
        density=mean_all(fl.density),
        volume_fraction=mean_all(fl.volume_fraction),
        contact_stress=sc,
        kinetic_stress=sk,
        stress=st,
        pressure=trace_half(st),
        contact_pressure=trace_half(sc),
        kinetic_pressure=trace_half(sk),
        bond_density=bond,
        interaction_density=inter,
        bond_fraction=jnp.where(hasi, bond / jnp.where(hasi, inter, 1.0), 0.0),
        flow_height=jnp.nanmean(hf),
        flow_height_per_frame=hf,
    )


@partial(jax.jit, static_argnames=("spec", "batch_size"))
def _mass_profiles(snaps: Snapshot, spec: _Spec, batch_size: int | None):
    g = jax.lax.map(lambda s: _particles(s, spec)[2], snaps, batch_size=batch_size)
    n_all = g.shape[0] * g.shape[2]
    return jnp.sum(g[..., 0], axis=(0, 2)) / n_all, jnp.sum(g[..., 3], axis=(0, 2)) / n_all


def mass_profiles(
    snapshots: Snapshot,
    L: float,
    y_grid,
    dx: float,
    h: float,
    *,
    x_averaged: bool = False,
    y_binned: bool = False,
    batch_size: int | None = None,
):
    """(density [ny] kg m-3, volume fraction [ny]) of :func:`profiles`, without the contacts,
    velocities and stresses (a fraction of their cost). Arguments as for :func:`profiles`.

    Example::

        rho, phi = mass_profiles(stacked, 3.2, y, dx, h, x_averaged=True, y_binned=True)
    """
    spec = _make_spec(L, y_grid, dx, h, x_averaged, y_binned, DEFAULT_BRANCH_ORDER, 1e-3)
    return _mass_profiles(snapshots, spec=spec, batch_size=batch_size)


def profiles(
    snapshots: Snapshot,
    L: float,
    y_grid,
    dx: float,
    h: float,
    *,
    x_averaged: bool = False,
    y_binned: bool = False,
    branch_order: int = DEFAULT_BRANCH_ORDER,
    density_threshold: float = 1e-3,
    batch_size: int | None = None,
) -> Profiles:
    """Depth profiles averaged over x and over the frames (the paper's profiles and error bars).

    snapshots: :class:`Snapshot` stacked along a leading time axis [T, ...]. L [] m period;
    y_grid [ny] m uniform heights; dx [] m column spacing; h [] m kernel width (the paper:
    ``default_grid``: dx = dy = 2 r_bar, h = 1.2 r_bar). Keyword options as in :func:`fields`;
    ``batch_size`` frames are vmapped together inside ``lax.map`` (None: one at a time).
    Returns :class:`Profiles` (shapes and units there).
    """
    spec = _make_spec(L, y_grid, dx, h, x_averaged, y_binned, branch_order, density_threshold)
    return _profiles(snapshots, spec=spec, batch_size=batch_size)
