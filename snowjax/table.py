"""The contact table: each pair once, in its owner's row, plus a reverse index for the other end.

Row i (one per disk up to the last flowing one) lists in K slots the disks j it owns among
those with d_ij < r_i + r_j + skin at the last build (index N = empty): its neighbours on the
right (minimum image; ties: above). A ground disk (fixed, numbered after the last flowing one:
no row) is owned by the flowing disk it pairs with, and listed within ``r_i + r_j +
ground_skin``, from cells of its own along x. Ground-ground pairs are never listed. A pair
bonded in the table being rebuilt stays listed whatever its distance: a strong, compliant bond
can stretch beyond the skin before it breaks (docs/MODEL.md §8). A pair's history
lives in its one slot; the reverse index lists, for each row, the slots owned by its other
neighbours, so the step gathers the non-owner's share instead of a scatter-add. A rebuild
carries the history over by pair identity; :mod:`snowjax.neighbors` decides when. The build
and the remap: docs/MODEL.md §8 and docs/NOTES.md §4.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .barrier import stored
from .params import Config
from .state import ContactHistory, ErrorCode, on_device

__all__ = ["ContactTable", "TableBuilder", "table_builder", "remap_table_history",
           "native_rebuild", "bonded_rows", "bonded_rows_of_pairs", "MIN_ROW_CAPACITY"]

MIN_ROW_CAPACITY = 3
"""Fewest slots per row (owned and reverse) on allocation: a dilute start may cluster later."""


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["nbr", "nb_radius", "nb_mass", "nb_mobile", "rev_slot", "rev_row",
                 "did_buffer_overflow"],
    meta_fields=["n_total", "cell_capacity"])
@dataclasses.dataclass(frozen=True)
class ContactTable:
    """The owned slots and the reverse index of one system (leading batch axes allowed).

    Attributes:
      nbr: [K, R] int32, the neighbour j of slot k of row i (N = empty); slot-major so that
        the pair law vectorises along the R rows.
      nb_radius, nb_mass, nb_mobile: [K, R] the neighbour's radius [m], mass [kg], mobility
        (constants between builds).
      rev_slot, rev_row: [Kr, R] int32, the owned slot (k, j) of each pair that row i does not
        own (rev_row = N: empty).
      did_buffer_overflow: [] bool, a row, reverse row or cell was too small at the build.
      n_total: N; cell_capacity: disks per cell of the build.
    """

    nbr: jax.Array
    nb_radius: jax.Array
    nb_mass: jax.Array
    nb_mobile: jax.Array
    rev_slot: jax.Array
    rev_row: jax.Array
    did_buffer_overflow: jax.Array
    n_total: int
    cell_capacity: int

    @property
    def row_capacity(self) -> int:
        return int(self.nbr.shape[-2])

    @property
    def reverse_capacity(self) -> int:
        return int(self.rev_slot.shape[-2])

    @property
    def idx(self):
        """[..., 2, K R] pair-list view: each pair once, lower index first (N: empty)."""
        n = self.n_total
        xp = jnp if isinstance(self.nbr, jax.core.Tracer) else np  # host: no compiled program
        nbr = self.nbr if xp is jnp else np.asarray(self.nbr)
        row = xp.broadcast_to(xp.arange(nbr.shape[-1]), nbr.shape)
        ok = nbr < n
        i = xp.where(ok, xp.minimum(row, nbr), n).reshape(nbr.shape[:-2] + (-1,))
        j = xp.where(ok, xp.maximum(row, nbr), n).reshape(i.shape)
        out = xp.stack([i, j], axis=-2)
        return out if xp is jnp else on_device(out)  # int64 on the host: int32 without x64


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: a static jit argument
class TableBuilder:
    """Builds contact tables for one system (radii, masses and mobility fixed)."""

    config: Config
    radius: np.ndarray
    mass: np.ndarray
    mobile: np.ndarray
    n_rows: int
    n_cx: int
    n_cy: int
    cell_x: float
    cell_y: float
    y_offset: float
    band_height: float
    n_bands: int
    ground_skin: float
    n_gx: int
    ground_cell_x: float
    zone_bands: int

    @property
    def n_total(self) -> int:
        return int(self.radius.shape[0])

    @property
    def ground_ratio(self) -> float:
        """skin / ground skin: the factor of the ground term in the rebuild criterion."""
        return self.config.skin / self.ground_skin

    def criterion(self, displacement, band):
        """:func:`snowjax.neighbors.displacement_criterion` of this system [m] (jit-able)."""
        from .neighbors import displacement_criterion

        return displacement_criterion(displacement, band, jnp.asarray(self.mobile),
                                      self.n_bands, self.zone_bands, self.ground_ratio)

    def bands(self, position):
        """[N] int32 height band of each disk (jit-able; one compiled program when eager)."""
        return _bands(position, self.y_offset, self.band_height, self.n_bands)

    def allocate(self, position, extra_capacity: int = 0, bonded=None) -> ContactTable:
        """A table for ``position`` (host), sized from its fullest cell and rows plus head room
        (``Config.row_headroom`` slots, one more for a row with ground pairs within a wider
        ground skin, ``Config.capacity_multiplier`` for cells); each
        ``extra_capacity`` adds one slot to both row kinds and one place to the cells.
        ``bonded``: as for :meth:`rebuild`.
        """
        position = jnp.asarray(position)
        cells, owned, reverse, grounded = (int(x) for x in _counts(self, position, bonded))
        cfg = self.config
        cap = int(math.ceil(cells * cfg.capacity_multiplier)) + 1 + extra_capacity
        # within a ground skin wider than the skin, a row with ground pairs gains one as its
        # disk slides over the ground's bumps or settles: one slot more for those rows
        slack = int(self.ground_skin > cfg.skin)
        k = max(owned + cfg.row_headroom, grounded + cfg.row_headroom + slack,
                MIN_ROW_CAPACITY) + extra_capacity
        kr = max(reverse + cfg.row_headroom, MIN_ROW_CAPACITY) + extra_capacity
        return _build(self, position, k, kr, cap, bonded)

    def rebuild(self, position, table: ContactTable, bonded=None) -> ContactTable:
        """A table for ``position`` with the capacities of ``table`` (jit-able).

        ``bonded``: [E, R] int32, for each row disks that stay listed whatever their distance
        (N = none): the bonded pairs, from :func:`bonded_rows` or :func:`bonded_rows_of_pairs`.
        """
        return _build(self, position, table.row_capacity, table.reverse_capacity,
                      table.cell_capacity, bonded)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _bands(position, y_offset: float, band_height: float, n_bands: int):
    """The bands in XLA's arithmetic wherever they are computed: XLA divides by the constant
    ``band_height`` as a product with its reciprocal, which numpy's division does not repeat
    bit for bit, and a band is a floor."""
    b = jnp.floor((position[:, 1] + y_offset) / band_height).astype(jnp.int32)
    return jnp.clip(b, 0, n_bands - 1)


def bonded_rows(table: ContactTable, bond):
    """[K + Kr, R] the disks bonded to each row of ``table`` (``bond`` [K, R], its slots'
    bond states; N = none), through its owned slots and its reverse index (jit-able)."""
    n = table.n_total
    r = table.nbr.shape[-1]
    owned = jnp.where((table.nbr < n) & (bond > 0), table.nbr, n)
    owner = table.rev_row
    held = bond[table.rev_slot, jnp.clip(owner, 0, r - 1)] > 0
    return jnp.concatenate([owned, jnp.where((owner < n) & held, owner, n)]).astype(jnp.int32)


def bonded_rows_of_pairs(pairs, bond, n_rows: int, n_total: int) -> np.ndarray:
    """[E, R] the disks bonded to each of ``n_rows`` rows (N = none; E >= 1), from a pair list
    ``pairs`` [2, C] (N = empty slot) and its slots' bond states ``bond`` [C] (host)."""
    pairs, bond = np.asarray(pairs), np.asarray(bond)
    ok = (pairs[0] < n_total) & (pairs[1] < n_total) & (bond > 0)
    rows: list[list[int]] = [[] for _ in range(n_rows)]
    for i, j in zip(pairs[0][ok], pairs[1][ok], strict=True):
        for a, b in ((int(i), int(j)), (int(j), int(i))):
            if a < n_rows:
                rows[a].append(b)
    out = np.full((max([1] + [len(x) for x in rows]), n_rows), n_total, np.int32)
    for a, row in enumerate(rows):
        out[:len(row), a] = row
    return out


def table_builder(config: Config, radius, mass, mobile) -> TableBuilder:
    """The builder for disks with ``radius`` [N] m, ``mass`` [N] kg and ``mobile`` [N] bool."""
    radius = np.asarray(radius, np.float64)
    mass = np.asarray(mass, np.float64)
    mobile = np.asarray(mobile, bool)
    n_rows = int(np.nonzero(mobile)[0].max()) + 1 if mobile.any() else 0
    reach = 2.0 * float(radius.max()) + config.skin
    n_cx = max(1, int(config.length / reach))
    y_offset = float(config.ground_radius) + reach
    y_box = y_offset + 2.0 * config.height + 1.0
    n_cy = max(1, int(math.ceil(y_box / reach)))
    n_bands = int(y_box / reach) + 2
    # the ground skin holds for the disks without rows (the ground, numbered after the last
    # flowing disk); a fixed disk with a row pairs through the flow's cells, with the skin
    ground_skin = config.skin if config.ground_skin is None else float(config.ground_skin)
    if not mobile[:n_rows].all():
        ground_skin = config.skin
    r_flow = float(radius[mobile].max()) if mobile.any() else 0.0
    r_fixed = float(radius[~mobile].max()) if (~mobile).any() else 0.0
    n_gx = max(1, int(config.length / (r_flow + r_fixed + ground_skin)))
    # a flowing disk more bands than this away from every fixed one cannot reach one before
    # the criterion rebuilds: it moved less than skin / 2 vertically (docs/MODEL.md §8)
    zone_bands = max(1, math.ceil((r_flow + r_fixed + 0.5 * config.skin) / reach))
    return TableBuilder(config, radius, mass, mobile, n_rows, n_cx, n_cy, config.length / n_cx,
                        reach, y_offset, reach, n_bands, ground_skin, n_gx,
                        config.length / n_gx, zone_bands)


def _candidates(b: TableBuilder, position, cap: int):
    """[M, R] candidate neighbours of each rowed disk (N = none; slot-major, as the table),
    cell overflow and the fullest cell: the rowed disks from the flow's cells, then the
    ground disks (no rows) from the ground's cells along x, ``ground_cell_x`` wide."""
    n, r = b.n_total, b.n_rows
    cx = jnp.floor(position[:, 0] / b.cell_x).astype(jnp.int32) % b.n_cx
    cy = jnp.clip(jnp.floor((position[:, 1] + b.y_offset) / b.cell_y).astype(jnp.int32),
                  0, b.n_cy - 1)
    n_cells = b.n_cx * b.n_cy
    cid = jnp.where(jnp.arange(n) < r, cy * b.n_cx + cx, n_cells)  # the ground: in no cell
    order = jnp.argsort(cid)
    start = jnp.searchsorted(cid[order], jnp.arange(n_cells + 1, dtype=cid.dtype))
    count = start[1:] - start[:-1]
    r = b.n_rows
    slot = jnp.arange(cap)[None, :, None]  # [1, cap, 1]

    def listed(first, size, members, base):
        """[D cap, R] the first ``size`` entries from ``first`` of ``members`` (N past them),
        for D cells per row: one gather for all cells and slots."""
        idx = jnp.minimum(first[:, None, :] + slot, members.shape[0] - 1)
        out = jnp.where(slot < size[:, None, :], base + members[idx], n)
        return out.reshape(out.shape[0] * cap, r)

    # the 3 x 3 cells around each row's, y-major (a column of cells counted once if n_cx < 3)
    dxs = sorted({d % b.n_cx for d in (-1, 0, 1)})
    dy = np.repeat(np.array([-1, 0, 1]), len(dxs))[:, None]
    dx = np.tile(np.array(dxs), 3)[:, None]
    y = cy[None, :r] + dy
    c = jnp.clip(y, 0, b.n_cy - 1) * b.n_cx + (cx[None, :r] + dx) % b.n_cx  # [D, R]
    size = jnp.where((y >= 0) & (y < b.n_cy), count[c], 0)
    cand = [listed(start[c], size, order, 0)]
    fullest = jnp.max(count)
    g = n - r
    if g:
        gx = jnp.floor(position[r:, 0] / b.ground_cell_x).astype(jnp.int32) % b.n_gx
        g_order = jnp.argsort(gx)
        g_start = jnp.searchsorted(gx[g_order], jnp.arange(b.n_gx + 1, dtype=gx.dtype))
        g_count = g_start[1:] - g_start[:-1]
        row_gx = jnp.floor(position[:r, 0] / b.ground_cell_x).astype(jnp.int32) % b.n_gx
        gdx = np.array(sorted({d % b.n_gx for d in (-1, 0, 1)}))[:, None]
        c = (row_gx[None, :] + gdx) % b.n_gx  # [Dg, R]
        cand.append(listed(g_start[c], g_count[c], g_order, r))
        fullest = jnp.maximum(fullest, jnp.max(g_count))
    return jnp.concatenate(cand), fullest > cap, fullest


def _classify(b: TableBuilder, position, cand, forced=None):
    """([M, R] owned, [M, R] reverse): neighbours (per-pair cutoff, no ground pairs) that row i
    owns, and those owned by the other end. ``forced`` [M, R] bool: candidates listed beyond
    the cutoff too (a bonded pair's second entry, so each is listed once)."""
    n, r = b.n_total, b.n_rows
    cfg = b.config
    radius = jnp.asarray(b.radius, position.dtype)
    mobile = jnp.asarray(b.mobile)
    cj = jnp.minimum(cand, n - 1)
    x, y = position[:, 0], position[:, 1]
    dx = x[cj] - x[None, :r]
    dx = dx - cfg.length * jnp.round(dx / cfg.length)
    dy = y[cj] - y[None, :r]
    skin = jnp.where(cand >= r, jnp.asarray(b.ground_skin, position.dtype),
                     jnp.asarray(cfg.skin, position.dtype))  # a ground pair: the ground skin
    reach = radius[None, :r] + radius[cj] + skin
    row = jnp.arange(r)[None, :]
    near = dx * dx + dy * dy < reach * reach
    if forced is not None:
        near = near ^ forced  # a forced entry counts only where the cell entry does not
    ok = (cand < n) & (cand != row) & near & (mobile[None, :r] | mobile[cj])
    owns = (cand >= r) | (dx > 0) | ((dx == 0) & (dy > 0))  # d_ji = -d_ij exactly
    return ok & owns, ok & ~owns


def _with_bonded(b: TableBuilder, cand, bonded):
    """The candidates [M, R] with the rows' bonded disks appended, and which are appended."""
    if bonded is None:
        return cand, None
    bonded = jnp.asarray(bonded, cand.dtype)
    forced = jnp.concatenate([jnp.zeros(cand.shape, bool), bonded < b.n_total])
    return jnp.concatenate([cand, bonded]), forced


@functools.partial(jax.jit, static_argnums=0)
def _counts(b: TableBuilder, position, bonded=None):
    cand, _, cells = _candidates(b, position, 16)  # generous: exact counts on the host
    cand, forced = _with_bonded(b, cand, bonded)
    owned, reverse = _classify(b, position, cand, forced)
    if not b.n_rows:
        return cells, 0, 0, 0
    per_row = jnp.sum(owned, axis=0)
    on_ground = jnp.any(owned & (cand >= b.n_rows), axis=0)
    return (cells, jnp.max(per_row), jnp.max(jnp.sum(reverse, axis=0)),
            jnp.max(jnp.where(on_ground, per_row, 0)))


def _smallest(cand, keep, k: int, n: int):
    """[k, R] the k smallest kept candidates of each row, ascending (N = none), and overflow.

    k rounds of a column minimum over the M candidates, faster on CPU than XLA's sort, which
    top_k and argsort lower to (docs/PERFORMANCE.md, "What made the difference").
    """
    key = stored(jnp.where(keep, cand, n), cand[0, 0] >= 0)  # computed once, not per round
    prev = jnp.full(key.shape[1:], -1, key.dtype)
    out = []
    for _ in range(k):
        prev = jnp.min(jnp.where(key > prev[None], key, n), axis=0)
        out.append(prev)
    return jnp.stack(out).astype(jnp.int32), jnp.max(jnp.sum(keep, axis=0)) > k


# jitted as a whole: op by op, every process compiled each of its small programs anew
# (docs/PERFORMANCE.md, session 28)
@functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
def _build(b: TableBuilder, position, k: int, kr: int, cap: int, bonded=None) -> ContactTable:
    n, r = b.n_total, b.n_rows
    position = jax.lax.stop_gradient(position)
    cand, cell_over, _ = _candidates(b, position, cap)
    cand, forced = _with_bonded(b, cand, bonded)
    owned, reverse = _classify(b, position, cand, forced)
    nbr, own_over = _smallest(cand, owned, k, n)  # [K, R]
    rev_row, rev_over = _smallest(cand, reverse, kr, n)  # [Kr, R]: the owners
    # the slot of row i in its owner's row
    owner_rows = nbr[:, jnp.clip(rev_row, 0, r - 1)]  # [K, Kr, R]
    hit = owner_rows == jnp.arange(r)[None, None, :]
    rev_slot = jnp.argmax(hit, axis=0).astype(jnp.int32)
    # a reverse entry whose owner has no room for it (owner row overflow) is dropped: flagged
    rev_lost = jnp.any((rev_row < n) & ~jnp.any(hit, axis=0))
    j = jnp.minimum(nbr, n - 1)
    dtype = position.dtype
    return ContactTable(
        nbr, jnp.asarray(b.radius, dtype)[j], jnp.asarray(b.mass, dtype)[j],
        jnp.asarray(b.mobile)[j] & (nbr < n), rev_slot, rev_row,
        cell_over | own_over | rev_over | rev_lost, n, cap)


def remap_table_history(old: ContactTable, history: ContactHistory, new: ContactTable,
                        touching_old=None):
    """Carry per-slot history [K, R] from ``old`` to ``new`` (same disks).

    A new slot (k, i) holding j takes the old slot of the same pair from row i, or from row j
    when the pair changed owner. Returns (history on ``new``, error bits): BOND_LOST when a
    bonded old pair is not in ``new``, CONTACT_LOST likewise for a touching old pair when
    ``touching_old`` is given.
    """
    n = old.n_total
    r = old.nbr.shape[-1]
    rows = jnp.arange(r)[None, None, :]

    def find(src, dst):
        """For each slot of ``dst``: where its pair sits in ``src`` (same row, or the row of
        its neighbour), as (found, slot, row)."""
        same = (dst.nbr[:, None, :] == src.nbr[None, :, :])  # [Kd, Ks, R]
        j = jnp.clip(dst.nbr, 0, r - 1)
        other = (src.nbr[:, j] == rows).transpose(1, 0, 2) & (dst.nbr < r)[:, None, :]
        ok = (dst.nbr < n)[:, None, :]
        same, other = same & ok, other & ok
        in_same = jnp.any(same, axis=1)
        slot = jnp.where(in_same, jnp.argmax(same, axis=1), jnp.argmax(other, axis=1))
        row = jnp.where(in_same, rows[0], j)
        return in_same | jnp.any(other, axis=1), slot, row

    found, slot, row = find(old, new)
    new_history = ContactHistory(*(jnp.where(found, h[slot, row], 0.0) for h in history))
    kept, _, _ = find(new, old)
    kept = kept | (old.nbr >= n)
    err = jnp.where(jnp.any(~kept & (history.bond > 0)), ErrorCode.BOND_LOST, 0)
    if touching_old is not None:
        err = err | jnp.where(jnp.any(~kept & touching_old), ErrorCode.CONTACT_LOST, 0)
    return new_history, err.astype(jnp.int32)


def native_rebuild(b: TableBuilder, position, table: ContactTable, history: ContactHistory):
    """:meth:`TableBuilder.rebuild` and :func:`remap_table_history` as one native call
    (:mod:`snowjax.native`, which must be available): the same table and history, bit for bit.

    Returns (table with the capacities of ``table``, history on it, error bits). The history
    is gathered in JAX from the call's slot map, so its derivatives flow as through
    :func:`remap_table_history`.
    """
    from . import native

    n, dtype = b.n_total, position.dtype
    k, r = table.nbr.shape[-2:]
    kr = table.reverse_capacity
    i32 = jnp.int32
    types = [jax.ShapeDtypeStruct((k, r), i32), jax.ShapeDtypeStruct((k, r), dtype),
             jax.ShapeDtypeStruct((k, r), dtype), jax.ShapeDtypeStruct((k, r), bool),
             jax.ShapeDtypeStruct((kr, r), i32), jax.ShapeDtypeStruct((kr, r), i32),
             jax.ShapeDtypeStruct((), bool), jax.ShapeDtypeStruct((k, r), i32),
             jax.ShapeDtypeStruct((), i32)]
    call = jax.ffi.ffi_call(native.REBUILD_TARGET, types, vmap_method="sequential")
    cfg = b.config
    nbr, nb_radius, nb_mass, nb_mobile, rev_slot, rev_row, over, src, err = call(
        jax.lax.stop_gradient(position), jnp.asarray(b.radius, dtype),
        jnp.asarray(b.mass, dtype), jnp.asarray(b.mobile, i32), table.nbr.astype(i32),
        jax.lax.stop_gradient(history.bond).astype(dtype),
        n_cx=np.int64(b.n_cx), n_cy=np.int64(b.n_cy), cap=np.int64(table.cell_capacity),
        cell_x=np.float64(b.cell_x), cell_y=np.float64(b.cell_y),
        y_offset=np.float64(b.y_offset), length=np.float64(cfg.length),
        skin=np.float64(cfg.skin), ground_skin=np.float64(b.ground_skin),
        n_gx=np.int64(b.n_gx), ground_cell_x=np.float64(b.ground_cell_x),
        bond_lost_bit=np.int64(ErrorCode.BOND_LOST))
    new = ContactTable(nbr, nb_radius, nb_mass, nb_mobile, rev_slot, rev_row, over, n,
                       table.cell_capacity)
    found, flat = src >= 0, jnp.maximum(src, 0)
    moved = ContactHistory(*(jnp.where(found, h.reshape(-1)[flat], 0.0) for h in history))
    return new, moved, err
