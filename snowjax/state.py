"""PyTree state of a simulation and the particle system it runs on.

Shapes: N = flowing disks + ground disks (flowing first, ground last); the contact table
(:mod:`snowjax.table`) has K slots for each of R rows (one row per disk up to the last flowing
one), so per-contact history is [K, R]. Its pair-list view ``State.pairs`` [2, C = K R] joins
disks ``pairs[0, c] < pairs[1, c]`` (each pair once; empty slots hold index N in both rows) and
``State.pair_history`` is the history aligned with it.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["System", "ContactHistory", "State", "ErrorCode", "describe_error", "on_device",
           "as_array"]


def on_device(tree):
    """``tree`` with its host leaves (numpy arrays, scalars) put on the default device; JAX
    arrays and tracers pass unchanged. Unlike ``jnp.asarray``, which compiles one small
    program per shape for a numpy array (JAX 0.10), it compiles nothing.

    Example::

        on_device({"x": np.zeros(3)})["x"]  # a float32 jax.Array
    """
    return jax.tree_util.tree_map(lambda x: x if isinstance(x, jax.Array) else jax.device_put(x),
                                  tree)


def as_array(x, dtype):
    """``jnp.asarray(x, dtype)`` without a compiled program for host input ``x`` (cast by
    numpy, rounding to nearest as XLA does); a JAX array goes through ``jnp.asarray``.

    Example::

        as_array(np.arange(3.0), jnp.float32)
    """
    if isinstance(x, jax.Array):
        return jnp.asarray(x, dtype)
    return jax.device_put(np.asarray(x, jnp.dtype(dtype)))


class System(NamedTuple):
    """Per-particle constants (arrays, not differentiated).

    radius [N] m; mass [N] kg (per metre of depth); inertia [N] kg m2 (m r^2 / 2);
    mobile [N] bool (False for the fixed ground disks).
    """

    radius: Any
    mass: Any
    inertia: Any
    mobile: Any

    @property
    def n_mobile(self) -> int:
        return int(jnp.sum(self.mobile))


class ContactHistory(NamedTuple):
    """Per-contact history ([K, R] in a State, [C] in a pair list): it lives with the contact
    and survives neighbour rebuilds.

    shear: linear-contact shear spring force F_s [N] along the tangent t = (-n_y, n_x).
    bond: bond state in [0, 1] (exact rule: 0 or 1).
    bond_normal: bond normal force Fb_n [N] (compression positive).
    bond_shear: bond shear force Fb_s [N].
    bond_moment: bond moment M_b acting on the lower-index disk [N m].
    """

    shear: Any
    bond: Any
    bond_normal: Any
    bond_shear: Any
    bond_moment: Any

    @classmethod
    def zeros(cls, shape, dtype) -> ContactHistory:
        z = as_array(np.zeros(shape, jnp.dtype(dtype)), dtype)
        return cls(z, z, z, z, z)


class State(NamedTuple):
    """Dynamic state.

    position [N,2] m (x in [0, L)); velocity [N,2] m s-1 (at the half step, leapfrog);
    angular_velocity [N] rad s-1; history: ContactHistory [K, R]; neighbors: the
    :class:`snowjax.table.ContactTable` (``neighbors.idx`` [2, C] its pair-list view);
    displacement [N,2] m since the last rebuild
    (unwrapped); band [N] int32 height band of each disk at the last rebuild; time [] s;
    step [] int; error [] int32 bit set of :class:`ErrorCode`; criterion [] m, the
    neighbour-list displacement criterion of ``displacement``; rebuilds [] int32, the
    number of neighbour-list rebuilds so far.
    """

    position: Any
    velocity: Any
    angular_velocity: Any
    history: ContactHistory
    neighbors: Any
    displacement: Any
    band: Any
    time: Any
    step: Any
    error: Any
    criterion: Any
    rebuilds: Any = 0

    @property
    def pairs(self):
        """[2, C] pair-list view of the contact table: each pair once, lower index first."""
        return self.neighbors.idx

    @property
    def pair_history(self) -> ContactHistory:
        """The history [C] aligned with :attr:`pairs` (both copies of a pair are equal)."""
        return ContactHistory(*(h.reshape(h.shape[:-2] + (-1,)) for h in self.history))


class ErrorCode:
    """Bits of ``State.error``; checked on the host between compiled chunks."""

    NAN = 1
    OVERLAP = 2
    NEIGHBOR_OVERFLOW = 4
    STALE_NEIGHBORS = 8
    BOND_LOST = 16
    CONTACT_LOST = 32

    NAMES = {
        NAN: "non-finite position or velocity (NaN/inf)",
        OVERLAP: ("runaway overlap (> Config.max_overlap_ratio x the smaller radius) or a disk "
                  "through the ground row: time step too large or forces exploding"),
        NEIGHBOR_OVERFLOW: "neighbour-list or cell-list capacity overflow",
        STALE_NEIGHBORS: "displacement exceeded the neighbour skin between rebuilds",
        BOND_LOST: "a bonded pair found no room in the rebuilt contact table (a full row)",
        CONTACT_LOST: "a touching pair was missing after a neighbour rebuild",
    }


def describe_error(code: int) -> str:
    names = [txt for bit, txt in ErrorCode.NAMES.items() if int(code) & bit]
    return "; ".join(names) if names else "no error"
