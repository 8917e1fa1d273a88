"""From snapshots to profiles: the paper's coarse-graining of a recording.

:func:`coarse_grain_frames` averages the snapshots of a recording over x and time (Lucy kernel,
h = 1.2 r_bar, on a 2 r_bar grid; ``docs/MODEL.md``). :class:`TimeProfiles` coarse-grains
every ``window`` snapshots on a fixed grid, for profiles through time (paper Fig 10).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import coarse_grain as cg
from .params import Config

__all__ = ["ProfileSet", "coarse_grain_frames", "TimeProfiles", "GRID_ROWS_BUCKET"]

GRID_ROWS_BUCKET = 8
"""Rows of :func:`coarse_grain_frames`' grid are computed in multiples of this (recompiles)."""


class ProfileSet(NamedTuple):
    """Profiles on ``height`` [m] named as in the result Dataset (see :mod:`snowjax.io`)."""

    height: np.ndarray
    velocity: np.ndarray
    velocity_std: np.ndarray
    velocity_y: np.ndarray
    density: np.ndarray
    volume_fraction: np.ndarray
    pressure: np.ndarray
    contact_pressure: np.ndarray
    kinetic_pressure: np.ndarray
    stress_xx: np.ndarray
    stress_xy: np.ndarray
    stress_yy: np.ndarray
    bond_fraction: np.ndarray
    bond_density: np.ndarray
    flow_height: float


def _same_pair_count(frames):
    """Frames padded to one pair count with empty slots (index N, inactive): a reallocation
    of the contact table during the recording makes later frames longer."""
    c = max(int(np.shape(f.pair_i)[-1]) for f in frames)
    out = []
    for f in frames:
        pad = c - int(np.shape(f.pair_i)[-1])
        if pad == 0:
            out.append(f)
            continue
        n = int(np.shape(f.positions)[0])

        def grow(x, fill, pad=pad):
            x = jnp.asarray(x)
            return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)])

        out.append(f._replace(pair_i=grow(f.pair_i, n), pair_j=grow(f.pair_j, n),
                              force=grow(f.force, 0), branch=grow(f.branch, 0),
                              active=grow(f.active, False), bonded=grow(f.bonded, 0)))
    return out


def coarse_grain_frames(frames, cfg: Config) -> ProfileSet:
    """The paper's averaging: Lucy kernel h = 1.2 r_bar on a 2 r_bar grid, mean over x and t.

    Velocity, stress, pressure and bonds use the paper's 2D grid; density and volume fraction
    use the mass-conserving cell average (see the comment below).
    """
    # stacked on the host: a jitted stack would compile once per leaf shape
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                                     *_same_pair_count(frames))
    top = float(np.max(stacked.positions[..., 1])) + cfg.r_max
    y_grid, dx, h = cg.default_grid(top, cfg.r_mean)
    ny = y_grid.size
    # The grid's row count is static in the compiled coarse-graining, and it follows the flow
    # top: computed on a grid rounded up to GRID_ROWS_BUCKET rows and cut back, one compiled
    # version serves every top within a bucket. A row's values do not depend on the rows
    # above it, and the flow height lies below the cut (the added rows hold no disks).
    y_big = np.arange(-(-ny // GRID_ROWS_BUCKET) * GRID_ROWS_BUCKET) * dx
    pr = cg.profiles(stacked, cfg.length, y_big, dx, h)
    # Density and volume fraction from the mass-conserving variant (kernel averaged exactly over
    # x and over each y cell): point samples of a kernel narrower than the grid spacing alias
    # the layering next to the ground (the 2D-grid volume fraction exceeded 1 there).
    density, phi = cg.mass_profiles(stacked, cfg.length, y_big, dx, h, x_averaged=True,
                                    y_binned=True)
    a = lambda x: np.asarray(x, dtype=float)[:ny]  # noqa: E731
    st = a(pr.stress)
    return ProfileSet(
        height=a(pr.y), velocity=a(pr.velocity_x), velocity_std=a(pr.velocity_x_std),
        velocity_y=a(pr.velocity_y), density=a(density),
        volume_fraction=a(phi), pressure=a(pr.pressure),
        contact_pressure=a(pr.contact_pressure), kinetic_pressure=a(pr.kinetic_pressure),
        stress_xx=st[..., 0, 0], stress_xy=st[..., 0, 1], stress_yy=st[..., 1, 1],
        bond_fraction=a(pr.bond_fraction), bond_density=a(pr.bond_density),
        flow_height=float(pr.flow_height),
    )


class TimeProfiles:
    """Profiles through time: every ``window`` snapshots coarse-grained on one fixed grid.

    The grid reaches ``2 H`` (a grid that followed the flow top would recompile every window).

    Args:
      window: snapshots per profile; config: the run's configuration.

    Example::

        tp = TimeProfiles(10, cfg); tp.add(snap, t)  # after every chunk
        ds = tp.add_to(ds)  # profile_velocity[profile_time, profile_height], ...
    """

    def __init__(self, window: int, config: Config):
        self.window = max(1, int(window))
        self.config = config
        self.frames: list = []
        self.times: list = []
        self.profiles: list = []  # (t_mid, {name: array})

    def add(self, frame, time: float) -> None:
        self.frames.append(frame)
        self.times.append(float(time))
        if len(self.frames) < self.window:
            return
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *self.frames)
        y, dx, h = cg.default_grid(2.0 * self.config.height, self.config.r_mean)
        pr = cg.profiles(stacked, self.config.length, y, dx, h)
        self.profiles.append((float(np.mean(self.times)), {
            "velocity": np.asarray(pr.velocity_x, float),
            "velocity_std": np.asarray(pr.velocity_x_std, float),
            "bond_fraction": np.asarray(pr.bond_fraction, float),
            "volume_fraction": np.asarray(pr.volume_fraction, float),
            "flow_height": float(pr.flow_height)}))
        self.frames, self.times = [], []

    def add_to(self, ds):
        """``ds`` with the profiles through time (``profile_*`` variables) added."""
        if not self.profiles:
            return ds
        heights = np.asarray(cg.default_grid(2.0 * self.config.height,
                                             self.config.r_mean)[0], float)

        def stacked(name):
            return np.stack([p[name] for _, p in self.profiles])

        ds = ds.assign_coords(
            profile_time=("profile_time", np.array([t for t, _ in self.profiles]), {
                "units": "s", "long_name": "simulated time at the centre of the averaging window"}),
            profile_height=("profile_height", heights,
                            {"units": "m", "long_name": "height above the ground-disk centres"}))
        for name, units in (("velocity", "m s-1"), ("velocity_std", "m s-1"),
                            ("bond_fraction", "1"), ("volume_fraction", "1")):
            ds[f"profile_{name}"] = (("profile_time", "profile_height"), stacked(name), {
                "units": units, "long_name": f"{name} profile through time"})
        ds["profile_flow_height"] = ("profile_time",
                                     np.array([p["flow_height"] for _, p in self.profiles]),
                                     {"units": "m", "long_name": "flow height through time"})
        return ds
