"""Neighbour lists on jax-md's ``partition``, a rebuild criterion, and history remapping.

The list is jax-md's cell-list ``OrderedSparse`` list (pairs i < j, cutoff 2 r_max + skin) with
ground-ground pairs masked out. jax-md's own ``update`` rebuilds when any disk moved more than
half the skin since the last build. In an avalanche the whole column translates at up to
~30 m/s, so that absolute criterion would rebuild every few steps even though neighbours hardly
move relative to each other. snowjax instead rebuilds on a *relative* criterion, exact for pair
detection:

* At a build, disks are binned into horizontal bands of height >= cutoff; each step the
  displacement since the build, Delta_i, is split into the mean x-displacement of its band D_b
  and a residual r_i.
* A pair that was not listed had |d_0| > cutoff; it can touch only if |Delta_i - Delta_j| >
  skin. For disks in the same or adjacent bands |Delta_i - Delta_j| <= 2 max|r| +
  max_adjacent |D_b - D_b'|; disks two or more bands apart must also close a vertical gap >= skin,
  which only the residuals can do. So no contact is missed while
  ``criterion = 2 max|r| + max_adjacent |D_b - D_b'| < skin``.

The rebuild is forced when ``criterion >= (1 - rebuild_safety) * skin``; exceeding the skin is
flagged (:class:`snowjax.state.ErrorCode` STALE_NEIGHBORS) and the run retries from its last good
state. After a rebuild the per-contact history is carried to the new slots by matching pair keys
(sorted search), and contacts or bonds that fell out of the list are flagged, never dropped
silently. Overflow of the list is flagged by jax-md and handled by reallocation on the host.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax_md import partition

from .params import Config
from .space import strip
from .state import ContactHistory, ErrorCode

__all__ = ["NeighborBuilder", "neighbor_builder", "remap_history", "displacement_criterion"]


@dataclasses.dataclass(frozen=True)
class NeighborBuilder:
    neighbor_fn: object
    y_offset: float
    band_height: float
    n_bands: int
    n_total: int
    n_mobile: int

    def offset(self, position):
        return position + jnp.array([[0.0, self.y_offset]], position.dtype)

    def allocate(self, position, extra_capacity: int = 0):
        # jax-md relies on implicit rank promotion internally; allow it just for its calls.
        with jax.numpy_rank_promotion("allow"):
            return self.neighbor_fn.allocate(self.offset(position), extra_capacity=extra_capacity)

    def rebuild(self, position, nbrs):
        """Unconditional rebuild (inside jit) keeping the allocated capacity."""
        p = self.offset(position)
        # jax-md rebuilds when the displacement from the reference exceeds dr_threshold / 2 = 0:
        # moving the reference away by 1 m forces it.
        far = dataclasses.replace(nbrs, reference_position=p + jnp.array([[0.0, 1.0]], p.dtype))
        with jax.numpy_rank_promotion("allow"):
            return self.neighbor_fn.update(p, far)

    def bands(self, position):
        b = jnp.floor((position[:, 1] + self.y_offset) / self.band_height).astype(jnp.int32)
        return jnp.clip(b, 0, self.n_bands - 1)


@functools.lru_cache(maxsize=32)
def neighbor_builder(config: Config, n_total: int, n_mobile: int) -> NeighborBuilder:
    """Neighbour-list functions for a configuration, built once per process and cached.

    Caching matters: jax-md's NeighborList carries static fields, and lists from two separately
    built ``neighbor_fn`` objects are different PyTree types (MODEL.md).
    """
    space = strip(config.length)
    cutoff = config.cutoff
    y_offset = config.ground_radius + cutoff
    y_box = y_offset + 2.0 * config.height + 1.0
    box = jnp.array([config.length, y_box])

    def mask_ground_pairs(idx):
        # idx [N, M] candidate neighbours of each disk; ground disks are the last ones.
        row = jnp.arange(idx.shape[0])[:, None]
        both_ground = (row >= n_mobile) & (idx >= n_mobile) & (idx < n_total)
        return jnp.where(both_ground, n_total, idx)

    fn = partition.neighbor_list(
        space.displacement,
        box,
        r_cutoff=cutoff,
        dr_threshold=0.0,
        capacity_multiplier=config.capacity_multiplier,
        custom_mask_function=mask_ground_pairs,
        format=partition.OrderedSparse,
    )
    band_height = cutoff
    n_bands = int(y_box / band_height) + 2
    return NeighborBuilder(fn, y_offset, band_height, n_bands, n_total, n_mobile)


def pair_keys(pairs, n_total: int):
    i, j = pairs[0].astype(jnp.int32), pairs[1].astype(jnp.int32)
    valid = i < n_total
    big = jnp.iinfo(jnp.int32).max
    return jnp.where(valid, i * (n_total + 1) + j, big), valid


def remap_history(old_pairs, old_history: ContactHistory, new_pairs, n_total: int,
                  touching_old=None):
    """Carry per-contact history from old pair slots to new ones by pair identity.

    Returns (new_history, error_bits). Error bits flag an old bonded pair (BOND_LOST) or an old
    touching pair (CONTACT_LOST, when ``touching_old`` is given) absent from the new list.
    """
    old_key, old_valid = pair_keys(old_pairs, n_total)
    new_key, new_valid = pair_keys(new_pairs, n_total)
    order = jnp.argsort(old_key)
    sorted_old = old_key[order]
    pos = jnp.clip(jnp.searchsorted(sorted_old, new_key), 0, old_key.shape[0] - 1)
    found = (sorted_old[pos] == new_key) & new_valid
    src = order[pos]
    new_history = ContactHistory(*(jnp.where(found, h[src], jnp.zeros_like(h[src]))
                                   for h in old_history))
    # Which old pairs survive?
    sorted_new = jnp.sort(new_key)
    pos_n = jnp.clip(jnp.searchsorted(sorted_new, old_key), 0, new_key.shape[0] - 1)
    kept = sorted_new[pos_n] == old_key
    err = jnp.where(jnp.any(old_valid & (old_history.bond > 0) & ~kept), ErrorCode.BOND_LOST, 0)
    if touching_old is not None:
        err = err | jnp.where(jnp.any(old_valid & touching_old & ~kept), ErrorCode.CONTACT_LOST, 0)
    return new_history, err.astype(jnp.int32)


def displacement_criterion(displacement, band, mobile, n_bands: int):
    """The relative-displacement criterion (see module docstring) [m]."""
    dx = jnp.where(mobile, displacement[:, 0], 0.0)
    w = mobile.astype(displacement.dtype)
    total = jax.ops.segment_sum(dx, band, n_bands)
    count = jax.ops.segment_sum(w, band, n_bands)
    mean = total / jnp.maximum(count, 1.0)
    resid_x = displacement[:, 0] - mean[band]
    resid = jnp.sqrt(resid_x**2 + displacement[:, 1] ** 2)
    rmax = jnp.max(jnp.where(mobile, resid, 0.0))
    occupied = count > 0
    adj = jnp.abs(mean[1:] - mean[:-1])
    adj = jnp.max(jnp.where(occupied[1:] & occupied[:-1], adj, 0.0))
    return 2.0 * rmax + adj
