"""The steady-state test: when has the kinetic energy reached a plateau?

Example::

    steady_state(times, kinetic_energy, window=10.0).steady
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["SteadyState", "steady_state"]


@dataclasses.dataclass
class SteadyState:
    """Result of the plateau test on a kinetic-energy series."""

    steady: bool
    time: float  # s, when the plateau was declared (nan if not)
    relative_drift: float  # |slope| * horizon / mean over the last window
    window: float  # s


def steady_state(times, energy, window: float = 10.0, horizon: float = 10.0,
                 tolerance: float = 0.03, floor: float = 1e-3,
                 min_time: float = 0.0) -> SteadyState:
    """Kinetic-energy plateau test (the paper: "the kinetic energy reaches a steady value").

    Over the last two windows of ``window`` s: (1) a least-squares line through KE(t) over the
    last window drifts by less than ``tolerance`` of the window mean over ``horizon`` s; (2) the
    means of the last two windows differ by less than ``tolerance``. A last-window mean below
    ``floor`` J/m (a stopped flow) is steady. ``docs/MODEL.md`` explains the choice.

    Args:
      times [s], energy [J/m]: the series; window, horizon [s]; tolerance [-]; floor [J/m];
      min_time [s]: not steady before this time.

    Example::

        steady_state(t, ke, window=10.0).steady
    """
    t = np.asarray(times, dtype=float)
    e = np.asarray(energy, dtype=float)
    if t.size < 3 or t[-1] - t[0] < 2 * window or t[-1] < min_time:
        return SteadyState(False, float("nan"), float("nan"), window)
    sel = t >= t[-1] - window
    prev = (t >= t[-1] - 2 * window) & ~sel
    tt, ee = t[sel], e[sel]
    if tt.size < 3:  # a window of fewer than 3 samples (window <= 2 sampling intervals)
        return SteadyState(False, float("nan"), float("nan"), window)
    mean = float(np.mean(ee))
    if mean < floor:
        return SteadyState(True, float(t[-1]), 0.0, window)
    slope = float(np.polyfit(tt - tt.mean(), ee, 1)[0])
    drift = max(abs(slope) * horizon / mean,
                abs(mean - float(np.mean(e[prev]))) / mean if prev.any() else np.inf)
    ok = drift < tolerance
    return SteadyState(ok, float(t[-1]) if ok else float("nan"), drift, window)
