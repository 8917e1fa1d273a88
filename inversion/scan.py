"""A fixed design of points scored before a fit, whose best become its starts.

A fit's starts that lie a few ln-units from the optimum do not reach it within a few Adam
steps (the twin of 2026-12-22, ``docs/RESULTS.md``). A scan runs a design of points as one
batch, from the fit's initial state and with its spin-up, and the points with the lowest chi2
become the starts (``FitSpec.scan``; ``snowjax fit --scan corners``).

Example::

    spec = FitSpec(scan=scan_design("corners"))   # 8 points; the best 3 start the fit
"""

from __future__ import annotations

import numpy as np

__all__ = ["CORNERS", "DESIGNS", "scan_design", "best_points"]

CORNERS = tuple((a, f, g) for a in (0.3, 3.0) for f in (0.3, 3.0) for g in (0.35, 0.55))
"""The 2^3 factorial design: eta_a and eta_f at 0.3 and 3 (-+1.2 in ln eta about 1), mu_g at
0.35 and 0.55 (the scenarios' sheared flows lie between)."""

DESIGNS = {"corners": CORNERS}


def scan_design(text: str) -> tuple:
    """The points of a scan: a design's name (:data:`DESIGNS`) or 'eta_a,eta_f,mu_g;...'.

    Example::

        scan_design("0.3,0.3,0.55;3,3,0.35")   # ((0.3, 0.3, 0.55), (3.0, 3.0, 0.35))
    """
    text = str(text).strip()
    if text in DESIGNS:
        return DESIGNS[text]
    points = []
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        try:
            vals = tuple(float(v) for v in part.split(","))
        except ValueError:
            vals = ()
        if len(vals) != 3:
            raise ValueError(f"scan: a point is 'eta_a,eta_f,mu_g', got {part!r} (or name a "
                             f"design: {', '.join(DESIGNS)})")
        points.append(vals)
    if not points:
        raise ValueError(f"scan: no points in {text!r} (a design: {', '.join(DESIGNS)}, or "
                         "'eta_a,eta_f,mu_g;...')")
    return tuple(points)


def best_points(losses, n: int) -> np.ndarray:
    """Indices of the ``n`` lowest finite ``losses``, lowest first (a failed point: NaN).

    Example::

        best_points([3.0, np.nan, 1.0, 2.0], 2)   # [2, 3]
    """
    losses = np.asarray(losses, float)
    ok = np.flatnonzero(np.isfinite(losses))
    if ok.size < n:
        raise ValueError(f"scan: only {ok.size} of {losses.size} points ran without a "
                         f"simulation error, and the fit needs {n} starts; scan more points "
                         "or fit with fewer starts")
    return ok[np.argsort(losses[ok], kind="stable")][:n]
