"""When to rebuild the contact table, and history remapping between pair lists.

:func:`displacement_criterion` [m] is relative: each disk's displacement since the last build
is split into its height band's mean x-displacement and a residual, so a column that
translates as a whole (up to ~30 m/s in an avalanche) does not rebuild; a flowing disk near the
fixed ground counts its whole displacement, against the ground skin. No contact is missed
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


def displacement_criterion(displacement, band, mobile, n_bands: int, zone_bands: int = 1,
                           ground_ratio: float = 1.0):
    """The relative-displacement criterion [m of ``Config.skin``] (docs/MODEL.md §8).

    Args:
      displacement: [N, 2] m since the last build; band: [N] int32 height band at the build;
      mobile: [N] bool; n_bands: number of bands (static); zone_bands: a flowing disk within
        this many bands of a fixed one may reach it (static, ``TableBuilder.zone_bands``);
      ground_ratio: skin / ground skin (``TableBuilder.ground_ratio``).

    The larger of the flowing pairs' bound (twice the largest residual from the band's mean
    x-displacement, plus the largest jump of that mean between adjacent bands of flowing disks)
    and, scaled by ``ground_ratio``, the largest displacement of a flowing disk near a fixed
    one: the ground does not move, so a column sliding over it as a block reaches the trigger
    once it has slid the ground skin's share.

    Example::

        displacement_criterion(jnp.array([[0.01, 0.0], [0.0, 0.0]]), jnp.array([1, 0]),
                               jnp.array([True, False]), 2, 1, 1 / 3)  # 0.01 / 3 m
    """
    dt = displacement.dtype
    dx = jnp.where(mobile, displacement[:, 0], 0.0)
    dy = jnp.where(mobile, displacement[:, 1], 0.0)
    w = mobile.astype(dt)
    total = jax.ops.segment_sum(dx, band, n_bands)
    count = jax.ops.segment_sum(w, band, n_bands)
    mean = total / jnp.maximum(count, 1.0)
    resid = jnp.sqrt((dx - mean[band]) ** 2 + dy**2)
    r_mobile = jnp.max(jnp.where(mobile, resid, 0.0))
    flowing = count > 0
    adj = jnp.abs(mean[1:] - mean[:-1])
    adj = jnp.max(jnp.where(flowing[1:] & flowing[:-1], adj, 0.0), initial=0.0)
    # two flowing disks move relative to each other by at most |r_i| + |r_j| + |D_b - D_b'|
    flow = 2.0 * r_mobile + adj
    # a flowing disk closes in on a fixed one by its whole displacement
    near = jax.ops.segment_sum(1.0 - w, band, n_bands) > 0
    for _ in range(zone_bands):
        no = jnp.zeros((1,), bool)
        near = near | jnp.concatenate([near[1:], no]) | jnp.concatenate([no, near[:-1]])
    sq = jnp.where(mobile & near[band], dx * dx + dy * dy, 0.0)
    ground = jnp.sqrt(jnp.max(sq, initial=0.0)) * jnp.asarray(ground_ratio, dt)
    return jnp.maximum(flow, ground)
