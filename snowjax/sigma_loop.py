"""<sigma> as the paper defines it: the depth-averaged stress measured in the steady flow, with
F_a and sigma_b iterated until the targeted (eta_a, eta_f) hold (issue 17, reading b).

:func:`measured_sigma` reads a run's depth-averaged pressure; :func:`calibrate_sigma` runs a
spec, measures <sigma>, reruns with ``RunSpec.sigma_ref`` set to it (warm, from the previous
run's end) and stops when the value used and the value measured agree within ``tolerance``.
The default, lithostatic reading needs no loop (``docs/MODEL.md``, section 13).

Example::

    cal = calibrate_sigma(RunSpec(eta_a=2.2, eta_f=0.9, ground_friction=0.5))
    cal.sigma_ref, cal.converged, cal.result.profiles.velocity
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .spec import RunSpec

__all__ = ["measured_sigma", "calibrate_sigma", "SigmaCalibration"]


def measured_sigma(profiles) -> float:
    """Depth-averaged pressure (sigma_xx + sigma_yy) / 2 [Pa] of a recording's profiles (a
    :class:`snowjax.recording.ProfileSet`), over the bins between the ground and its flow
    height, weighted by bin (the grid is uniform)."""
    y = np.asarray(profiles.height, float)
    p = np.asarray(profiles.pressure, float)
    inside = (y <= float(profiles.flow_height)) & np.isfinite(p)
    if not inside.any():
        raise ValueError("measured_sigma: no pressure bin below the flow height")
    return float(np.mean(p[inside]))


class SigmaCalibration(NamedTuple):
    """sigma_ref [Pa]: the last value used; converged: whether it matched its measurement;
    history: [(sigma used, sigma measured)] per run [Pa]; result: the last run's RunResult."""

    sigma_ref: float
    converged: bool
    history: list
    result: object


def calibrate_sigma(spec: RunSpec, tolerance: float = 0.05, max_runs: int = 5,
                    progress: bool = False, log: Callable[[str], None] = print,
                    warm_start=None, **run_kwargs) -> SigmaCalibration:
    """Iterate <sigma> to the steady flow's own depth-averaged stress.

    Args:
      spec: the run (its protocol is used for every run; ``spec.sigma_ref`` starts the loop,
        None: the lithostatic estimate); tolerance: relative |measured - used| / used at which
        it stops; max_runs: most runs; warm_start: the first run's start (a final state of
        the same column, e.g. a finished run under the previous <sigma>; None: the spec's
        start); run_kwargs: passed to :func:`snowjax.run.run`.
    """
    from .run import run

    if not tolerance > 0:
        raise ValueError(f"calibrate_sigma: tolerance must be > 0, got {tolerance}")
    if int(max_runs) < 1:
        raise ValueError(f"calibrate_sigma: max_runs must be >= 1, got {max_runs}")
    history, warm, current = [], warm_start, spec
    for k in range(int(max_runs)):
        res = run(current, progress=progress, warm_start=warm, **run_kwargs)
        if res.profiles is None:
            raise ValueError(f"calibrate_sigma: run {k + 1} ended {res.status!r} without a "
                             "recording; no stress to measure")
        used, got = float(res.sigma_ref), measured_sigma(res.profiles)
        history.append((used, got))
        log(f"<sigma> run {k + 1}: used {used:.1f} Pa, measured {got:.1f} Pa "
            f"({got / used - 1:+.1%})")
        if abs(got - used) <= tolerance * used:
            return SigmaCalibration(used, True, history, res)
        current, warm = dataclasses.replace(spec, sigma_ref=got), res.final_state
    return SigmaCalibration(history[-1][0], False, history, res)
