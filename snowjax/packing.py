"""Dense initial column of flowing disks over a fixed ground row (PFC-style grow and relax).

Disks are placed at random with shrunken radii, grown to full size under a soft ceiling and
relaxed (FIRE quenches, an anneal, a quartic polish); see :func:`pack_column`. SI units; x is
periodic with period ``length``; the ground is ``length / (2 r_g)`` touching disks of radius
r_g with centres at y = 0. The ceiling stands at ``y_top = height + (pi/4) r_g``, so the space
between the ground row's surface and the ceiling has area ``length * height``; it is removed
before the flow, which starts with a free surface. The same seed gives the same arrays on a
given machine. The protocol: docs/MODEL.md §9 and docs/NOTES.md §2; timings:
docs/PERFORMANCE.md ("Packing").
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["PackedColumn", "pack_column", "packing_radii"]


class PackedColumn(NamedTuple):
    """A packed column: flowing disks above a fixed ground row (SI units).

    Attributes:
      positions: [n, 2] m, flowing-disk centres; x in [0, length), y above the ground row.
      radii: [n] m, flowing-disk radii, each in [r_min, r_max].
      ground_positions: [g, 2] m, ground-disk centres (y = 0, x = (k + 1/2) 2 r_g).
      ground_radii: [g] m, all equal to ground_radius.
      achieved_volume_fraction: area covered by the flowing disks between the ground row's
        surface and the ceiling, over length * height [-] (docs/NOTES.md §2).
      max_overlap: largest overlap r_i + r_j - d_ij of flowing-flowing and flowing-ground
        pairs, as a fraction of r_min [-] (the dropped ceiling not counted).
    """

    positions: jax.Array
    radii: jax.Array
    ground_positions: jax.Array
    ground_radii: jax.Array
    achieved_volume_fraction: float
    max_overlap: float


# Protocol constants, dimensionless (length unit: mean diameter r_min + r_max; mass 1 per disk;
# the time unit follows from k and the unit mass).
_STIFFNESS = 1.0e6  # k of the packing energy; large so that FIRE's 1e-6 force floor is negligible
_GROW_STAGES = (0.5, 0.7, 0.85, 0.96)  # radius scale s of the quenched growth stages
_ANNEAL_SCALE = (0.96, 1.0)  # s grows linearly over the anneal
# Thermal speed over the anneal (start, end); vt / sqrt(k) is the typical overlap of a
# collision: 4 % of the mean diameter at the start, 1 % at the end.
_ANNEAL_SPEED = (40.0, 10.0)
_ANNEAL_DT = 0.2 / math.sqrt(_STIFFNESS)  # velocity-Verlet step, ~1/20 of a contact period
_ANNEAL_CHUNK = 5_000  # steps per jitted call (the neighbour list is checked between calls)
_FIRE_DT_MAX = 0.4 / math.sqrt(_STIFFNESS)
_FIRE_FTOL = 1.0e-10 * _STIFFNESS  # stop when max |F| is below k * 1e-10 mean diameters
_FIRE_MAX_STEPS = 50_000
# Polish (step 6): FIRE on U = k / (p d0^(p-2)) sum delta^p with p = 4, d0 the largest overlap
# when the polish starts, so that the quartic contact stiffness 3 k (delta / d0)^2 stays <= 3 k;
# FIRE's step is halved accordingly.
_POLISH_POWER = 4
_POLISH_DT_MAX = _FIRE_DT_MAX / 2.0
_POLISH_FTOL = 1.0e-8 * _STIFFNESS
_SKIN = 0.4  # neighbour-list skin, mean diameters
_MAX_REALLOCATIONS = 8


class _Spec(NamedTuple):
    """Validated arguments of ``pack_column`` (floats in SI units)."""

    n_particles: int | None
    length: float
    height: float
    r_min: float
    r_max: float
    volume_fraction: float
    ground_radius: float
    n_ground: int
    seed: int


def _real(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    return float(value)


def _positive(name: str, value) -> float:
    value = _real(name, value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return value


def _integer(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


def _validate(n_particles, length, height, r_min, r_max, volume_fraction, ground_radius, seed):
    length, height = _positive("length", length), _positive("height", height)
    r_min, r_max = _positive("r_min", r_min), _positive("r_max", r_max)
    ground_radius = _positive("ground_radius", ground_radius)
    if r_max < r_min:
        raise ValueError(f"r_max must be >= r_min, got r_max={r_max} < r_min={r_min}")
    volume_fraction = _real("volume_fraction", volume_fraction)
    if not (0.0 < volume_fraction <= 0.9):
        raise ValueError(
            f"volume_fraction must be in (0, 0.9] (2D random close packing is ~0.84-0.86), "
            f"got {volume_fraction}"
        )
    if n_particles is not None:
        n_particles = _integer("n_particles (None or an int)", n_particles, 1)
    seed = _integer("seed", seed, 0)
    n_ground = round(length / (2.0 * ground_radius))
    if n_ground < 1 or abs(n_ground * 2.0 * ground_radius - length) > 1e-9:
        raise ValueError(
            f"length must be an integer multiple of the ground-disk diameter 2 * ground_radius "
            f"(within 1e-9 m) so that the touching ground row spans the period exactly; got "
            f"length={length}, 2 * ground_radius={2.0 * ground_radius} "
            f"(ratio {length / (2.0 * ground_radius)})"
        )
    min_height = 2.0 * r_max + (1.0 - math.pi / 4.0) * ground_radius
    if height <= min_height:
        raise ValueError(
            f"height must be > 2 r_max + (1 - pi/4) r_g = {min_height} so that disk centres "
            f"can be placed between the ground row and the ceiling, got {height}"
        )
    reach = max(2.0 * r_max, r_max + ground_radius) + _SKIN * (r_min + r_max)
    if length <= 2.0 * reach:
        raise ValueError(
            f"length must be > {2.0 * reach} (twice the neighbour reach, for the periodic "
            f"minimum image with r_max={r_max}, ground_radius={ground_radius}), got {length}"
        )
    return _Spec(
        n_particles, length, height, r_min, r_max, volume_fraction, ground_radius, n_ground, seed
    )


def _draw_radii(rng, n_particles, target_area, r_min, r_max):
    """Radii ~ U[r_min, r_max]; without n_particles, as many as make the area closest to target."""
    if n_particles is not None:
        return rng.uniform(r_min, r_max, n_particles)
    # Every disk has area >= pi r_min^2, so this many draws always reach the target area.
    n_draw = int(target_area / (math.pi * r_min**2)) + 2
    radii = rng.uniform(r_min, r_max, n_draw)
    area = np.cumsum(np.pi * radii**2)
    n = int(np.argmin(np.abs(area - target_area))) + 1
    return radii[:n]


def _ceiling(height: float, ground_radius: float) -> float:
    """Height y_top [m] of the packing's ceiling above the ground-disk centres.

    The column is the space between the ground row's surface and the ceiling: the strip
    0 <= y <= y_top less the upper halves of the ground disks, of area
    L (y_top - pi r_g / 4).  y_top = height + pi r_g / 4 makes that area exactly L * height,
    i.e. the ceiling stands height - (1 - pi/4) r_g above the tops of the ground disks.
    """
    return height + 0.25 * math.pi * ground_radius


def _contacts(pos, rad, pairs, n, length):
    """Overlaps [m] and lens areas [m2] of the touching pairs among ``pairs`` ([2, p] indices,
    padded with len(pos)) that involve a flowing disk (index < n)."""
    n_tot = pos.shape[0]
    i, j = pairs
    keep = (i < n_tot) & (j < n_tot)
    i, j = i[keep], j[keep]
    keep = (i < n) | (j < n)
    i, j = i[keep], j[keep]
    d = pos[i] - pos[j]
    d[:, 0] -= length * np.round(d[:, 0] / length)
    dist = np.hypot(d[:, 0], d[:, 1])
    r1, r2 = rad[i], rad[j]
    touching = r1 + r2 > dist
    dist, r1, r2 = dist[touching], r1[touching], r2[touching]
    # Lens of two intersecting circles (neither inside the other: overlaps are a few % of r).
    a1 = r1**2 * np.arccos(np.clip((dist**2 + r1**2 - r2**2) / (2 * dist * r1), -1.0, 1.0))
    a2 = r2**2 * np.arccos(np.clip((dist**2 + r2**2 - r1**2) / (2 * dist * r2), -1.0, 1.0))
    kite = (-dist + r1 + r2) * (dist + r1 - r2) * (dist - r1 + r2) * (dist + r1 + r2)
    lens = a1 + a2 - 0.5 * np.sqrt(np.maximum(kite, 0.0))
    return r1 + r2 - dist, lens


def _area_below(level, y, r):
    """Area [m2] of each disk (centre height y, radius r) below the line y' = level."""
    h = np.clip(level - y, -r, r)
    return r**2 * np.arccos(-h / r) + h * np.sqrt(np.maximum(r**2 - h**2, 0.0))


@functools.lru_cache(maxsize=8)
def _machinery(n: int, n_ground: int, length: float, y_top: float, r_cut: float, skin: float):
    """Neighbour list and the jitted FIRE and anneal loops, in dimensionless units.

    Particles 0..n-1 are the flowing disks, n..n+n_ground-1 the fixed ground disks.
    """
    # imported here: jax_md's package import compiles its rigid-body shapes, which only a
    # packing that misses the cache (snowjax.cache) should pay for (docs/PERFORMANCE.md)
    from jax_md import minimize, partition

    n_tot = n + n_ground
    mobile = jnp.arange(n_tot) < n
    box = np.array([length, y_top + 3.0 * (r_cut + skin)])

    def displacement(ra, rb, **unused):
        d = ra - rb
        return jnp.stack([d[0] - length * jnp.round(d[0] / length), d[1]])

    def shift(r, dr, **unused):
        r = r + dr
        return jnp.stack([jnp.mod(r[:, 0], length), r[:, 1]], axis=1)

    cells = np.floor(box / (r_cut + skin))
    neighbor_fn = partition.neighbor_list(
        displacement,
        box,
        r_cut,
        dr_threshold=skin,
        capacity_multiplier=1.5,
        disable_cell_list=bool(np.any(cells < 3)),
        format=partition.OrderedSparse,
    )

    def pair_overlaps(r, neighbor, radii, scale):
        rad = jnp.where(mobile, radii * scale, radii)
        i, j = neighbor.idx[0], neighbor.idx[1]
        ic = jnp.minimum(i, n_tot - 1)
        jc = jnp.minimum(j, n_tot - 1)
        valid = (i < n_tot) & (j < n_tot) & (mobile[ic] | mobile[jc])
        d = r[ic] - r[jc]
        dx = d[:, 0] - length * jnp.round(d[:, 0] / length)
        dist = jnp.sqrt(jnp.where(valid, dx**2 + d[:, 1] ** 2, 1.0))
        return jnp.where(valid, jnp.maximum(rad[ic] + rad[jc] - dist, 0.0), 0.0), rad

    def energy(r, neighbor, radii, scale, d0, power):
        """U = k / (p d0^(p-2)) sum delta^p: p = 2 is the harmonic energy (docs/NOTES.md §2)."""
        ov, rad = pair_overlaps(r, neighbor, radii, scale)
        wall = jnp.where(mobile, jnp.maximum(r[:, 1] + rad - y_top, 0.0), 0.0)
        total = jnp.sum(ov**power) + jnp.sum(wall**power)
        return _STIFFNESS * total / (power * d0 ** (power - 2))

    grad = jax.grad(energy)

    def force_fn(power):
        def force(r, neighbor, radii, scale, d0=1.0):
            return -grad(r, neighbor, radii, scale, d0, power) * mobile[:, None]

        return force

    def update(nbrs, r):
        # jax-md's cell list broadcasts the [2] box against [n, 2] positions: allow that there,
        # and only there (the rest of this module is written rank-explicit).
        with jax.numpy_rank_promotion("allow"):
            return nbrs.update(r)

    def allocate(r, extra_capacity=0):
        with jax.numpy_rank_promotion("allow"):
            return neighbor_fn.allocate(r, extra_capacity=extra_capacity)

    def overflowed(nbrs):
        return nbrs.did_buffer_overflow != 0

    def fire_fn(power, dt_max, ftol):
        init_fn, apply_fn = minimize.fire_descent(
            force_fn(power), shift, dt_start=0.1 * dt_max, dt_max=dt_max
        )

        @jax.jit
        def fire(r, nbrs, radii, scale, d0=1.0):
            """FIRE until max |F| < ftol; returns positions, neighbour list, steps taken."""
            state = init_fn(r, neighbor=nbrs, radii=radii, scale=scale, d0=d0)

            def cond(carry):
                st, nb, k = carry
                busy = jnp.max(jnp.abs(st.force)) > ftol
                return (k < _FIRE_MAX_STEPS) & busy & ~overflowed(nb)

            def body(carry):
                st, nb, k = carry
                st = apply_fn(st, neighbor=nb, radii=radii, scale=scale, d0=d0)
                return st, update(nb, st.position), k + 1

            st, nb, k = lax.while_loop(cond, body, (state, nbrs, jnp.zeros((), jnp.int32)))
            return st.position, nb, k

        return fire

    fire = fire_fn(2, _FIRE_DT_MAX, _FIRE_FTOL)
    polish = fire_fn(_POLISH_POWER, _POLISH_DT_MAX, _POLISH_FTOL)
    force = force_fn(2)

    @jax.jit
    def anneal(r, v, nbrs, radii, s0, s1, vt0, vt1):
        """_ANNEAL_CHUNK velocity-Verlet steps, s and the thermal speed ramped linearly."""
        dt = _ANNEAL_DT

        def cond(carry):
            k, nb = carry[0], carry[4]
            return (k < _ANNEAL_CHUNK) & ~overflowed(nb)

        def body(carry):
            k, r, v, f, nb = carry
            frac = (k + 1) / _ANNEAL_CHUNK
            s = s0 + (s1 - s0) * frac
            vt = vt0 + (vt1 - vt0) * frac
            v = v + 0.5 * dt * f
            r = shift(r, dt * v)
            nb = update(nb, r)
            f = force(r, nb, radii, s)
            v = v + 0.5 * dt * f
            mean_v2 = jnp.maximum(jnp.sum(v**2) / n, 1e-300)  # mean |v|^2 of the flowing disks
            v = v * jnp.sqrt(vt**2 / mean_v2)  # isokinetic thermostat; ground rows stay 0
            return k + 1, r, v, f, nb

        f = force(r, nbrs, radii, s0)
        _, r, v, _, nb = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), r, v, f, nbrs))
        return r, nb, v

    @jax.jit
    def max_overlap(r, nbrs, radii):
        return jnp.max(pair_overlaps(r, nbrs, radii, 1.0)[0])

    return allocate, update, fire, polish, anneal, max_overlap


def _retry(allocate, update, nbrs, call, r):
    """Run ``call(nbrs)``; on neighbour-list overflow reallocate (outside jit) and rerun."""
    for _ in range(_MAX_REALLOCATIONS):
        out = call(nbrs)
        if not bool(out[1].did_buffer_overflow):  # out = (positions, nbrs, ...)
            return out
        # Reallocate at the state reached when the overflow was flagged (denser than `r`).
        reached = out[0]
        nbrs = update(allocate(reached, extra_capacity=16), r)
    raise RuntimeError(f"neighbour list still overflowing after {_MAX_REALLOCATIONS} tries")


def packing_radii(n_particles: int | None = None, length: float = 3.2, height: float = 2.5,
                  r_min: float = 0.032, r_max: float = 0.048, volume_fraction: float = 0.85,
                  ground_radius: float = 0.04, seed: int = 0) -> np.ndarray:
    """[n] m the flowing disks' radii that :func:`pack_column` with the same arguments packs,
    in its order, without packing them (the seed's first draws).

    Example::

        packing_radii(length=0.8, height=0.6, seed=0).shape  # (79,)
    """
    s = _validate(n_particles, length, height, r_min, r_max, volume_fraction, ground_radius, seed)
    return _draw_radii(np.random.default_rng(s.seed), s.n_particles,
                       s.volume_fraction * s.length * s.height, s.r_min, s.r_max)


def pack_column(
    n_particles: int | None = None,
    length: float = 3.2,
    height: float = 2.5,
    r_min: float = 0.032,
    r_max: float = 0.048,
    volume_fraction: float = 0.85,
    ground_radius: float = 0.04,
    seed: int = 0,
    dtype=jnp.float32,
    *,
    anneal_steps: int = 30_000,
) -> PackedColumn:
    """Pack flowing disks into a periodic column above a row of fixed ground disks.

    Args:
      n_particles: flowing disks; None: as many as make their total area closest to
        ``volume_fraction * length * height`` (1329 for the defaults and seed 0).
      length: period in x [m], a whole multiple of ``2 * ground_radius``. height: H [m], the
        area of the column is length * H (ceiling at H + (pi/4) r_g above the ground centres).
      r_min, r_max: radii uniform in [r_min, r_max] [m]. ground_radius: r_g [m].
      volume_fraction: target area fraction in (0, 0.9] [-]; only checked if n_particles given.
      seed: ``numpy.random.default_rng`` seed. dtype: of the result (the packing runs in fp64).
      anneal_steps: anneal steps, rounded up to a multiple of 5000 (0: plain quench).

    Returns a :class:`PackedColumn` (overlaps are reported, not removed); a parameter out of
    range raises ValueError naming it, its value and the range. Example:
      >>> col = pack_column(length=0.8, height=0.6, seed=0)  # doctest: +SKIP
      >>> col.positions.shape, col.achieved_volume_fraction, col.max_overlap  # doctest: +SKIP
      ((79, 2), 0.845..., 0.047...)
    """
    spec = _validate(
        n_particles, length, height, r_min, r_max, volume_fraction, ground_radius, seed
    )
    n_particles, length, height, r_min, r_max = spec[:5]
    volume_fraction, ground_radius, n_ground, seed = spec[5:]
    anneal_steps = _integer("anneal_steps", anneal_steps, 0)

    rng = np.random.default_rng(seed)
    radii = _draw_radii(rng, n_particles, volume_fraction * length * height, r_min, r_max)
    n = radii.shape[0]
    fill = float(np.sum(np.pi * radii**2)) / (length * height)
    if fill > 0.9:
        raise ValueError(
            f"n_particles={n} disks with radii in [{r_min}, {r_max}] would fill {fill:.3f} of "
            f"the {length} m x {height} m column; at most 0.9 can be packed"
        )
    y_top = _ceiling(height, ground_radius)
    x = rng.uniform(0.0, length, n)
    y = rng.uniform(ground_radius + r_max, y_top - r_max, n)
    ground_x = (np.arange(n_ground) + 0.5) * 2.0 * ground_radius

    unit = r_min + r_max  # mean diameter
    r_cut = max(2.0 * r_max, r_max + ground_radius) / unit
    pos0 = (
        np.concatenate([np.stack([x, y], axis=1), np.stack([ground_x, np.zeros(n_ground)], axis=1)])
        / unit
    )
    rad0 = np.concatenate([radii, np.full(n_ground, ground_radius)]) / unit
    v0 = rng.normal(size=(n + n_ground, 2)) * (np.arange(n + n_ground) < n)[:, None]

    with jax.enable_x64(True):
        allocate, update, fire, polish, anneal, max_overlap_fn = _machinery(
            n, n_ground, length / unit, y_top / unit, r_cut, _SKIN
        )
        r = jnp.asarray(pos0, jnp.float64)
        rad = jnp.asarray(rad0, jnp.float64)
        nbrs = allocate(r)

        def quench(r, nbrs, scale):
            r, nbrs, _ = _retry(allocate, update, nbrs, lambda nb: fire(r, nb, rad, scale), r)
            return r, nbrs

        for scale in _GROW_STAGES:
            r, nbrs = quench(r, nbrs, scale)

        # Anneal in chunks of _ANNEAL_CHUNK steps (anneal_steps is rounded up to a multiple),
        # each ramping s and the thermal speed over its share of the schedule.
        n_chunks = -(-anneal_steps // _ANNEAL_CHUNK)
        ramp = [c / max(n_chunks, 1) for c in range(n_chunks + 1)]
        scales = [_ANNEAL_SCALE[0] + (_ANNEAL_SCALE[1] - _ANNEAL_SCALE[0]) * f for f in ramp]
        speeds = [_ANNEAL_SPEED[0] + (_ANNEAL_SPEED[1] - _ANNEAL_SPEED[0]) * f for f in ramp]
        v = jnp.asarray(v0 * _ANNEAL_SPEED[0], jnp.float64)
        for c in range(n_chunks):
            args = (scales[c], scales[c + 1], speeds[c], speeds[c + 1])

            def chunk(nb, r=r, v=v, args=args):
                return anneal(r, v, nb, rad, *args)

            r, nbrs, v = _retry(allocate, update, nbrs, chunk, r)
        r, nbrs = quench(r, nbrs, 1.0)
        worst = float(max_overlap_fn(r, nbrs, rad))
        if worst > 0.0:  # the polish decision uses the jitted maximum; the report is redone below
            r_p, nbrs_p, _ = _retry(
                allocate, update, nbrs, lambda nb: polish(r, nb, rad, 1.0, worst), r
            )
            worst_p = float(max_overlap_fn(r_p, nbrs_p, rad))
            if np.all(np.isfinite(np.asarray(r_p))) and worst_p < worst:  # keep only a gain
                r, nbrs, worst = r_p, nbrs_p, worst_p
        if not np.all(np.isfinite(np.asarray(r))):
            raise RuntimeError(f"packing diverged (seed={seed}): non-finite positions")
        pairs = np.asarray(nbrs.idx)
        pos_all = np.asarray(r) * unit

    pos_all[:, 0] = np.mod(pos_all[:, 0], length)
    pos = pos_all[:n]
    overlap, lens = _contacts(
        pos_all, np.concatenate([radii, np.full(n_ground, ground_radius)]), pairs, n, length
    )
    # Covered area of the space between ground row and ceiling, over its area L * H: disk area
    # below the ceiling, less the lenses counted twice (flowing-flowing) or lying inside a
    # ground disk (flowing-ground).  Triple overlaps are neglected.
    covered = np.sum(_area_below(y_top, pos[:, 1], radii)) - np.sum(lens)
    phi = float(covered) / (length * height)
    worst = float(np.max(overlap, initial=0.0))

    positions = np.asarray(pos, dtype=dtype)
    # Rounding to a narrower dtype may carry x up to the period: wrap it back to 0.
    positions[:, 0] = np.where(positions[:, 0] >= np.asarray(length, dtype), 0, positions[:, 0])
    ground = np.stack([ground_x, np.zeros(n_ground)], axis=1)
    return PackedColumn(
        positions=jnp.asarray(positions, dtype),
        radii=jnp.asarray(radii, dtype),
        ground_positions=jnp.asarray(ground, dtype),
        ground_radii=jnp.full((n_ground,), ground_radius, dtype),
        achieved_volume_fraction=phi,
        max_overlap=worst / r_min,
    )
