"""Profile metrics and the flow-shape classifier, shared by the reproduction and the regime map.

:func:`profile_metrics` reads slip and surface velocity, shape, bond fractions and heights off
one coarse-grained profile; :func:`classify_shape` names its shape (stopped, plug, inverted,
two-layer, Bagnold, sheared). The definitions and thresholds are in ``docs/MODEL.md``.

Example::

    shape, share, y90 = classify_shape(ds["height"], ds["velocity"], ds.attrs["flow_height_m"])
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["ProfileMetrics", "profile_metrics", "classify_shape", "recording_mean_velocity",
           "SHAPE_EQUIVALENT", "V_STOPPED"]

V_STOPPED = 0.1  # m/s
PLUG_CONTRAST = 0.15
TWO_LAYER_SPLIT = 0.5
BAGNOLD_LOWER_SHARE = 0.55

SHAPE_EQUIVALENT = {
    "Bagnold": ("Bagnold",),
    "two-layer": ("two-layer",),
    "slab": ("two-layer",),
    "plug": ("plug",),
    "stopped": ("stopped",),
}


class ProfileMetrics(NamedTuple):
    slip_velocity: float  # m/s
    surface_velocity: float  # m/s
    max_velocity: float  # m/s
    lower_half_share: float  # (u(h/2) - u_b) / Delta
    layer_height: float  # y90 [m]
    shape: str
    bond_fraction: float
    bond_fraction_upper: float
    bond_fraction_lower: float
    flow_height: float  # m


def _body(height, velocity, flow_height):
    y = np.asarray(height, float)
    u = np.asarray(velocity, float)
    ok = np.isfinite(u) & (y > 0)
    if np.isfinite(flow_height):
        inside = ok & (y <= flow_height + 1e-9)
        if inside.sum() >= 2:
            ok = inside
    return ok


def classify_shape(height, velocity, flow_height) -> tuple[str, float, float]:
    """(shape, lower-half share, y90 [m]) of a velocity profile; criteria in the module docs."""
    ok = _body(height, velocity, flow_height)
    y, u = np.asarray(height, float)[ok], np.asarray(velocity, float)[ok]
    if y.size < 3:
        return "undefined", math.nan, math.nan
    h = float(flow_height) if np.isfinite(flow_height) else float(y[-1])
    u_b, u_s = float(u[0]), float(u[-1])
    delta = u_s - u_b
    if np.max(np.abs(u)) < V_STOPPED:
        return "stopped", math.nan, math.nan
    k = int(np.argmax(u >= u_b + 0.9 * delta)) if delta > 0 else 0
    if k > 0:
        y90 = float(y[k - 1] + (y[k] - y[k - 1]) * (u_b + 0.9 * delta - u[k - 1])
                    / (u[k] - u[k - 1]))
    else:
        y90 = float(y[0])
    share = float((np.interp(0.5 * h, y, u) - u_b) / delta) if delta != 0 else math.nan
    if abs(delta) < PLUG_CONTRAST * abs(u_s):
        return "plug", share, y90
    if delta < 0:
        return "inverted", share, y90
    if y90 <= TWO_LAYER_SPLIT * h:
        return "two-layer", share, y90
    return ("Bagnold" if share >= BAGNOLD_LOWER_SHARE else "sheared"), share, y90


def _weighted(values, weights, sel):
    v, w = np.asarray(values, float), np.asarray(weights, float)
    m = sel & np.isfinite(v) & np.isfinite(w)
    return float(np.sum(v[m] * w[m]) / np.sum(w[m])) if np.sum(w[m]) > 0 else math.nan


def profile_metrics(height, velocity, flow_height, bond_fraction=None,
                    density=None) -> ProfileMetrics:
    """Slip and surface velocity, shape, bond fractions and heights of one profile."""
    y = np.asarray(height, float)
    u = np.asarray(velocity, float)
    ok = _body(y, u, flow_height)
    shape, share, y90 = classify_shape(y, u, flow_height)
    if not ok.any():
        return ProfileMetrics(*([math.nan] * 5), shape, math.nan, math.nan, math.nan,
                              float(flow_height))
    ub, us = float(u[ok][0]), float(u[ok][-1])
    bf = bfu = bfl = math.nan
    if bond_fraction is not None:
        w = np.ones_like(y) if density is None else np.asarray(density, float)
        split = y90 if np.isfinite(y90) else 0.5 * float(np.nanmax(y[ok]))
        bf = _weighted(bond_fraction, w, ok)
        bfu = _weighted(bond_fraction, w, ok & (y > split))
        bfl = _weighted(bond_fraction, w, ok & (y <= split))
    layer = y90 if shape == "two-layer" else math.nan
    return ProfileMetrics(ub, us, float(np.nanmax(u[np.isfinite(u)])), share, layer, shape, bf,
                          bfu, bfl, float(flow_height))


def recording_mean_velocity(ds) -> float:
    """Mean of the mean-velocity series over the recording (the last ``frames`` entries)."""
    v = ds["mean_velocity"].values
    n = int(ds.attrs.get("frames", 0)) or v.size
    return float(np.mean(v[-n:])) if v.size else math.nan
