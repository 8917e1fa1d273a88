"""Set-up of a flow: ground row, packed column, start options (paper "Model setup").

Start options (``Start``):
  * ``v_ini``: uniform initial velocity along x [m s-1] on the first step;
  * ``sheared``: V(y) = v_shear * y / H with y the height above the ground-disk centres and H
    the packing height (paper scenario 6: V = 10 y / H);
  * ``bonded``: every touching flowing pair is bonded before the first step (scenarios 5, 6).
"""

from __future__ import annotations

import math
from importlib.metadata import version
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import cache, packing
from .packing import pack_column, packing_radii
from .params import Config, ParameterError
from .space import strip
from .state import State, System
from .system import make_system

__all__ = ["Start", "Column", "build_column", "initial_velocity", "bond_all_contacts"]


class Start(NamedTuple):
    v_ini: float = 0.0
    sheared: bool = False
    v_shear: float = 10.0
    bonded: bool = False


class Column(NamedTuple):
    system: System
    position: np.ndarray  # [N, 2] m, flowing disks first then ground
    n_mobile: int
    packing_volume_fraction: float
    packing_max_overlap: float
    seed: int


def _packing_args(config: Config, seed: int) -> tuple:
    """The arguments of :func:`snowjax.packing.pack_column` for ``config``'s column."""
    return (config.n_particles, config.length, config.height, config.r_min, config.r_max,
            config.volume_fraction, config.ground_radius, seed)


def build_column(config: Config, seed: int = 0) -> Column:
    """Pack the flowing disks (growth and relaxation) above a row of fixed ground disks.

    The packing is kept in the on-disk cache (:mod:`snowjax.cache`): a second call with the
    same geometry, seed and code reads it back instead of packing again.

    Example::

        col = build_column(Config(), seed=1)  # col.position [N, 2] m, col.n_mobile
    """
    args = _packing_args(config, seed)
    key = cache.entry_key("packing", {"args": args, "dtype": str(jnp.dtype(config.dtype)),
                                      "jax_md": version("jax-md")}, modules=(packing,))
    hit = cache.load(key)
    if hit is None:
        # jax-md (used by the packer) relies on implicit rank promotion internally
        with jax.numpy_rank_promotion("allow"):
            packed = pack_column(*args, dtype=jnp.dtype(config.dtype))
        hit = {"positions": np.asarray(packed.positions),
               "ground_positions": np.asarray(packed.ground_positions),
               "radii": np.asarray(packed.radii), "ground_radii": np.asarray(packed.ground_radii),
               "achieved_volume_fraction": np.asarray(float(packed.achieved_volume_fraction)),
               "max_overlap": np.asarray(float(packed.max_overlap))}
        cache.store(key, hit)
    pos = np.concatenate([hit["positions"], hit["ground_positions"]])
    radii = np.concatenate([hit["radii"], hit["ground_radii"]])
    n_mobile = int(hit["radii"].shape[0])
    mobile = np.arange(radii.shape[0]) < n_mobile
    system = make_system(radii, mobile, config)
    return Column(system, pos, n_mobile, float(hit["achieved_volume_fraction"]),
                  float(hit["max_overlap"]), seed)


def column_from_state(config: Config, ws, seed: int) -> Column:
    """The column a warm state ``ws`` (:class:`snowjax.engine.WarmStart`, flowing disks first,
    then the ground row) was run on, rebuilt from its disks instead of packing ``seed`` again;
    its ``position`` is the state's. ValueError where the last disks are not ``config``'s
    ground row, or the flowing ones not the radii that packing ``seed`` draws.

    Example::

        col = column_from_state(base.config, quick_initial("tail", 1), seed=1)
    """
    n_ground = round(config.length / (2.0 * config.ground_radius))
    radius = np.asarray(ws.radius).astype(jnp.dtype(config.dtype))
    position = np.asarray(ws.position)
    n_mobile = radius.shape[0] - n_ground
    ground = slice(n_mobile, None)
    if (n_mobile < 1 or not np.allclose(radius[ground], config.ground_radius)
            or not np.allclose(position[ground, 1], 0.0)):
        raise ValueError(f"the state's last {n_ground} disks are not the ground row of this "
                         f"column (radius {config.ground_radius} m at y = 0): it was run on "
                         "another configuration")
    drawn = packing_radii(*_packing_args(config, seed))
    if drawn.shape != (n_mobile,) or not np.allclose(radius[:n_mobile], drawn):
        raise ValueError(f"the state's {n_mobile} flowing disks are not packing seed {seed} of "
                         f"this column ({drawn.shape[0]} disks): it was run on another packing "
                         "or configuration")
    mobile = np.arange(radius.shape[0]) < n_mobile
    return Column(make_system(radius, mobile, config), position, int(n_mobile), math.nan,
                  math.nan, int(seed))


def initial_velocity(position, mobile, start: Start, config: Config):
    """[N, 2] initial velocities for the start option (zero on ground disks)."""
    for name in ("v_ini", "v_shear"):
        v = getattr(start, name)
        if not np.isfinite(v):
            raise ParameterError(f"Start.{name} must be finite, got {v}")
    position = np.asarray(position)
    vx = np.full(position.shape[0], float(start.v_ini))
    if start.sheared:
        vx = vx + start.v_shear * np.clip(position[:, 1], 0.0, None) / config.height
    vel = np.zeros_like(position)
    vel[:, 0] = np.where(np.asarray(mobile), vx, 0.0)
    return vel


def bond_all_contacts(state: State, system: System, length: float) -> State:
    """Bond every touching pair of flowing disks (initially bonded state)."""

    nbr = state.neighbors.nbr  # [K, R]: every pair once, in its owner's row
    n = state.position.shape[0]
    valid = nbr < n
    jc = jnp.where(valid, nbr, 0)
    ic = jnp.broadcast_to(jnp.arange(nbr.shape[1]), nbr.shape)
    branch = strip(length).displacement(state.position[ic], state.position[jc])
    dist = jnp.sqrt(jnp.sum(branch**2, axis=-1))
    touching = valid & (dist < system.radius[ic] + system.radius[jc])
    both_mobile = system.mobile[ic] & system.mobile[jc]
    bond = jnp.where(touching & both_mobile, 1.0, 0.0).astype(state.history.bond.dtype)
    return state._replace(history=state.history._replace(bond=bond))
