"""When to rebuild the contact table, and history remapping between pair lists.

:func:`displacement_criterion` [m] is relative: each disk's displacement since the last build
is split into its height band's mean x-displacement and a residual, so a column that
translates as a whole (up to ~30 m/s in an avalanche) does not rebuild. No contact is missed
while the criterion is below the skin; the step rebuilds at ``(1 - rebuild_safety) * skin``
and flags a full skin (``ErrorCode.STALE_NEIGHBORS``). :func:`remap_history` carries history
between any two pair lists by pair identity (e.g. a stored file's pair slots onto a new
table); contacts or bonds that fall out are flagged, never dropped silently. The criterion
and why it is safe: docs/MODEL.md §8.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .state import ContactHistory, ErrorCode

__all__ = ["remap_history", "displacement_criterion", "pair_keys"]


def pair_keys(pairs, n_total: int):
    """A key per slot that names the pair whichever end comes first (empty slots: int max)."""
    a, b = pairs[0].astype(jnp.int32), pairs[1].astype(jnp.int32)
    valid = (a < n_total) & (b < n_total)
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    big = jnp.iinfo(jnp.int32).max
    return jnp.where(valid, lo * (n_total + 1) + hi, big), valid


@functools.partial(jax.jit, static_argnums=3)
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
    """The relative-displacement criterion [m] (docs/MODEL.md §8).

    Args:
      displacement: [N, 2] m since the last build; band: [N] int32 height band at the build;
      mobile: [N] bool; n_bands: number of bands (static).

    A fixed disk does not move, so its residual is minus its band's mean: a column sliding as a
    block over the ground row rebuilds once it has slid a skin's worth (it would not if only the
    flowing disks counted, and contacts with the ground would be missed).
    """
    dx = jnp.where(mobile, displacement[:, 0], 0.0)
    w = mobile.astype(displacement.dtype)
    total = jax.ops.segment_sum(dx, band, n_bands)
    count = jax.ops.segment_sum(w, band, n_bands)
    mean = total / jnp.maximum(count, 1.0)  # a band of fixed disks only: 0
    resid_x = jnp.where(mobile, displacement[:, 0], 0.0) - mean[band]
    resid = jnp.sqrt(resid_x**2 + jnp.where(mobile, displacement[:, 1], 0.0) ** 2)
    r_mobile = jnp.max(jnp.where(mobile, resid, 0.0))
    r_fixed = jnp.max(jnp.where(mobile, 0.0, resid))
    occupied = jax.ops.segment_sum(jnp.ones_like(w), band, n_bands) > 0
    adj = jnp.abs(mean[1:] - mean[:-1])
    adj = jnp.max(jnp.where(occupied[1:] & occupied[:-1], adj, 0.0), initial=0.0)
    # two disks move relative to each other by at most |r_i| + |r_j| + |D_b - D_b'|: two
    # flowing ones, or one flowing and one fixed (two fixed disks never close in)
    return jnp.maximum(2.0 * r_mobile, r_mobile + r_fixed) + adj
