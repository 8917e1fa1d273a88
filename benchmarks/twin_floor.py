"""The chi2 a fit's protocol gives its own twin's truth: can the twin succeed at all?

    python benchmarks/twin_floor.py out/twin_truth_s22.nc --warm-from out/reproduce_s1/scenario_1.nc
        --truth 2,1.5,0.3 --spinup 30 --windows 8 [--also "0.1,10,0.5;0.3,3,0.4"]
        [--relax 6 --average 8]

Runs the members of ``snowjax fit`` (its full-size settings, the fit's packing seed) at the
truth, and at each ``--also`` point, from the warm state: ``--spinup`` s, then ``--windows``
iterations of the fit's relax + average (7 s), and prints each member's chi2 against the
truth file's profile (or the default profile ``front`` / ``tail``) per window, with its
depth-averaged velocity. ``--relax`` and ``--average`` set the window (default: the fit's
full-size 2 s + 5 s). A truth whose chi2 stays above ``inversion.fit.POOR_CHI2``
cannot be fitted by this protocol on this packing, whatever the optimiser does; a chi2 that
falls window by window means the spin-up is too short. Ends with one JSON line:
``{"chi2": {"truth": [...], "0.1,10,0.5": [...]}, "mean_velocity_m_s": {...}, "spinup_s": ...,
"window_s": ...}``.
"""

from __future__ import annotations

import argparse
import json
import resource
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target", help="the twin's truth file (snowjax run), or 'front' / 'tail'")
    ap.add_argument("--warm-from", required=True, help="result file whose final state starts "
                    "every member")
    ap.add_argument("--truth", required=True, help="eta_a,eta_f,mu_g of the truth")
    ap.add_argument("--also", default="", help="more members 'eta_a,eta_f,mu_g;...'")
    ap.add_argument("--spinup", type=float, default=30.0)
    ap.add_argument("--windows", type=int, default=6)
    ap.add_argument("--relax", type=float, default=None, help="s before each window's "
                    "average (default: the fit's)")
    ap.add_argument("--average", type=float, default=None, help="s of each window's average "
                    "(default: the fit's)")
    ap.add_argument("--seed", type=int, default=0, help="the fit's packing seed")
    ap.add_argument("--cpu-devices", type=int, default=2)
    a = ap.parse_args(argv)

    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)
    import dataclasses

    import numpy as np

    from inversion.fit import POOR_CHI2, Evaluator, to_unconstrained
    from inversion.misfit import simulated_profile
    from inversion.profiles import load_target
    from snowjax.cli import fit_settings
    from snowjax.io import read_result, warm_start_from_dataset

    def point(text):
        vals = tuple(float(v) for v in text.split(","))
        if len(vals) != 3:
            raise SystemExit(f"a point is eta_a,eta_f,mu_g, got {text!r}")
        return vals

    names = ["truth"] + [s.strip() for s in a.also.split(";") if s.strip()]
    points = [point(a.truth)] + [point(s) for s in names[1:]]
    base, spec = fit_settings(quick=False)
    base = dataclasses.replace(base, seed=a.seed)
    spec = dataclasses.replace(spec, **{k: v for k, v in (("relax", a.relax),
                                                          ("average", a.average))
                                        if v is not None})
    profile = load_target(a.target)
    ev = Evaluator(profile, base, spec)
    u = to_unconstrained(np.array(points), spec.mu_bounds)
    states = ev.warm_states(warm_start_from_dataset(read_result(a.warm_from, attrs=()),
                                                    a.warm_from), u.shape[0])
    chi2 = {n: [] for n in names}
    speed = {n: [] for n in names}
    t0 = time.perf_counter()
    t_flow = 0.0
    for w in range(a.windows + 1):
        transient = a.spinup if w == 0 else spec.relax
        losses, profiles, states, err = ev(u, states, transient)
        t_flow += transient + spec.average
        for k, n in enumerate(names):
            chi2[n].append(None if err[k] else round(float(losses[k]), 4))
            speed[n].append(None if profiles[k] is None else round(float(np.nanmean(
                simulated_profile(profiles[k])[1])), 3))
        print(f"window {w} (flow {t_flow:.0f} s, wall {time.perf_counter() - t0:.0f} s): " +
              ", ".join(f"{n} {chi2[n][-1]} ({speed[n][-1]} m/s)" for n in names), flush=True)
    floor = min(v for v in chi2["truth"] if v is not None) if any(
        v is not None for v in chi2["truth"]) else None
    print(f"the truth's lowest chi2 {floor} (POOR_CHI2 {POOR_CHI2:g})")
    print(json.dumps({"chi2": chi2, "mean_velocity_m_s": speed, "spinup_s": a.spinup,
                      "window_s": spec.relax + spec.average,
                      "truth": points[0], "seed": a.seed, "target": a.target,
                      "warm_from": a.warm_from,
                      "wall_s": round(time.perf_counter() - t0, 1),
                      "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                           / 1024.0)}))


if __name__ == "__main__":
    main()
