"""Session-35 probe: is the tail's plug hysteretic? (docs/RESULTS.md, session 35)

    python docs/perf/2026-12-24s35_hysteresis.py [WARM.nc] [--detour 11.6,0.0861,0.382]

Eight members of the full-size fit (its settings, smooth rule), all from the final state of
WARM.nc (default out/reproduce_s1/scenario_7.nc). Phase A, 28 s (two windows of 6 s + 8 s
average): members 0-3 run at the detour point, members 4-7 at their phase-B points. Phase B,
six windows: member k and member k + 4 run at the same point, the tail fit's iterates of
session 34. Same parameters, two histories: a member that does not return to its twin's
chi2 and speed shows that the flow, and so the fit's misfit, depends on its path.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

ap = argparse.ArgumentParser()
ap.add_argument("warm", nargs="?", default="out/reproduce_s1/scenario_7.nc")
ap.add_argument("--detour", default="11.6,0.0861,0.382")
ap.add_argument("--windows", type=int, default=6)
a = ap.parse_args()

from snowjax.cli import fit_settings, host_devices  # noqa: E402

host_devices(2)
import dataclasses  # noqa: E402

import numpy as np  # noqa: E402

from inversion.fit import Evaluator, to_unconstrained  # noqa: E402
from inversion.misfit import simulated_profile  # noqa: E402
from inversion.profiles import load_default  # noqa: E402
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402

points_b = [(10.0, 0.1, 0.35), (10.4, 0.0765, 0.359), (10.3, 0.0703, 0.333),
            (9.82, 0.0749, 0.308)]
detour = tuple(float(v) for v in a.detour.split(","))
base, spec = fit_settings(quick=False)
spec = dataclasses.replace(spec, relax=6.0, average=8.0)
ev = Evaluator(load_default("tail"), base, spec)
ua = to_unconstrained(np.array([detour] * 4 + points_b), spec.mu_bounds)
ub = to_unconstrained(np.array(points_b * 2), spec.mu_bounds)
states = ev.warm_states(warm_start_from_dataset(read_result(a.warm, attrs=()), a.warm), 8)
out = {"detour": detour, "points": points_b, "chi2": [], "speed": []}
for w in range(2 + a.windows):
    u = ua if w < 2 else ub
    losses, profiles, states, err = ev(u, states, spec.relax)
    speed = [None if p is None else round(float(np.nanmean(simulated_profile(p)[1])), 3)
             for p in profiles]
    out["chi2"].append([round(float(x), 4) for x in losses])
    out["speed"].append(speed)
    phase = "A" if w < 2 else "B"
    print(f"window {w} ({phase}, flow {(w + 1) * 14} s): " + "; ".join(
        f"{points_b[k]}: after detour {losses[k]:.4f} ({speed[k]} m/s), direct "
        f"{losses[k + 4]:.4f} ({speed[k + 4]} m/s)" for k in range(4)), flush=True)
print(json.dumps(out))
