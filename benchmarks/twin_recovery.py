"""Twin experiments: a synthetic profile from the exact-rule simulator at known parameters,
fitted from other starts with the smooth-rule inversion; one JSON line per case.

    python benchmarks/twin_recovery.py [--size full|quick] [--cases all|mu_g|cohesion]
        [--max-iter 6] [--protocol 2.0,0.5]

Cases: "all" fits (eta_a, eta_f, mu_g) from two starts; "mu_g" fits mu_g with eta known.
The protocol is the fit's cold one (spin-up then averaging window, seconds; the same for the
synthetic profile), on the full 3.2 m x 2.5 m column (--size full) or the 0.96 m x 0.8 m quick
column. Each line: case, size, true, starts, recovered, uncertainty (the *_std the method
reports), free parameters, unconstrained directions, iterations, wall time, peak memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import time

TRUTH = (1.0, 1.0, 0.25)
CASES = {
    "all": dict(free=("eta_a", "eta_f", "mu_g"), starts=((0.5, 2.0, 0.55), (2.0, 0.5, 0.4))),
    "mu_g": dict(free=("mu_g",), starts=((1.0, 1.0, 0.4), (1.0, 1.0, 0.15))),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="full", choices=["full", "quick"])
    ap.add_argument("--cases", default="all,mu_g")
    ap.add_argument("--max-iter", type=int, default=6)
    ap.add_argument("--protocol", default="2.0,0.5", help="spin-up, average [s]")
    ap.add_argument("--cpu-devices", type=int, default=2)
    a = ap.parse_args(argv)

    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)  # before JAX's backend starts
    from inversion.fit import fit
    from inversion.twin import synthetic_profile
    from snowjax.cli import small_fit_settings
    from snowjax.setup import build_column

    base, spec = small_fit_settings()
    if a.size == "full":
        base = dataclasses.replace(base, config=base.config.replace(length=3.2, height=2.5))
    spin, avg = (float(x) for x in a.protocol.split(","))
    spec = dataclasses.replace(spec, spinup=spin, average=avg, floor_m_s=0.1,
                               max_iter=a.max_iter, patience=3, learning_rate=0.25)
    column = build_column(base.config, base.seed)
    profile = synthetic_profile(base, TRUTH, spec, column=column)
    for case in a.cases.split(","):
        sp = dataclasses.replace(spec, **CASES[case])
        t0 = time.perf_counter()
        ds = fit(profile, base, sp, column=column)
        line = {
            "case": case, "size": a.size, "particles": int(column.n_mobile),
            "true": dict(zip(("eta_a", "eta_f", "mu_g"), TRUTH, strict=True)),
            "start": [dict(zip(("eta_a", "eta_f", "mu_g"), s, strict=True)) for s in sp.starts],
            "recovered": {k: float(ds[k]) for k in ("eta_a", "eta_f", "mu_g")},
            "uncertainty": {k: float(ds[f"{k}_std"]) for k in ("eta_a", "eta_f", "mu_g")},
            "free": list(sp.free), "unconstrained_directions":
                int(ds.attrs["unconstrained_directions"]),
            "iterations": int(ds.attrs["completed_iterations"]),
            "wall_s": round(time.perf_counter() - t0, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        }
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
