"""The Fig 7a member that failed (V_ini = 1 m/s, mu_g = 0.10, eta_a = 10, eta_f = 0.1, full size):
run it again under one change at a time and see when and whether it fails.

    python benchmarks/fig7a_failed_member.py VARIANT [--job KEY]
    # VARIANT: base | dt5e-5 | fp64 | seed<N>, or several joined by '+' (seed1+dt5e-5)

The job's own spec (``snowjax.catalogue.jobs(FULL)``; ``--job``, default fig7a_v1_mug0.10,
e.g. fig7b_v20), alone through :func:`snowjax.run.run`, with: nothing changed (base), dt =
5e-5 s, float64, or packing seed N. Every 2 s of flow one JSON
line: mean and largest disk speed, the lowest flowing-disk centre y_min [m] (a disk resting in
a valley of the ground row sits at ~0.06 m), the bond count; then the outcome (status, or the
failure with its time). Results: docs/REPRODUCE.md, "The failed Fig 7a member".
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import numpy as np


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    key = "fig7a_v1_mug0.10"
    if "--job" in argv:
        k = argv.index("--job")
        key = argv[k + 1]
        del argv[k:k + 2]
    variant = argv[0] if argv else "base"
    changes = variant.split("+")
    if "fp64" in changes:
        import jax

        jax.config.update("jax_enable_x64", True)
    from snowjax import reproduce as R
    from snowjax.rollout import SimulationError
    from snowjax.run import run

    known = {j.key: j for j in R.jobs(R.FULL)}
    if key not in known:
        raise SystemExit(f"unknown job {key!r}; seed-0 jobs: {sorted(known)}")
    spec = known[key].spec
    for change in changes:
        if change == "dt5e-5":
            spec = dataclasses.replace(spec, config=spec.config.replace(dt=5e-5))
        elif change == "fp64":
            spec = dataclasses.replace(spec, config=spec.config.replace(dtype="float64"))
        elif change.startswith("seed"):
            spec = dataclasses.replace(spec, seed=int(change[4:]))
        elif change != "base":
            raise SystemExit(f"unknown variant {change!r}: base, dt5e-5, fp64 or seed<N>")
    last = {}

    def on_chunk(ev):
        t = float(ev.observation.time)
        last["t"] = t
        if int(round(t * 10)) % 20:
            return
        s, m = ev.state, np.asarray(ev.system.mobile)
        v = np.asarray(s.velocity)[m]
        print(json.dumps(dict(job=key, variant=variant, t=round(t, 2), v_mean=float(v[:, 0].mean()),
                              v_max=float(np.abs(v).max()),
                              y_min=float(np.asarray(s.position)[m, 1].min()),
                              bonds=float(np.asarray(s.history.bond).sum()))), flush=True)

    t0 = time.perf_counter()
    try:
        r = run(spec, progress=False, on_chunk=on_chunk)
        out = dict(status=r.status, t_end=float(r.times[-1]),
                   v_recorded=float(np.mean(r.mean_velocity[-100:])))
    except SimulationError as e:
        out = dict(status="failed", error=str(e), t_fail=last.get("t"))
    wall = round(time.perf_counter() - t0, 1)
    print(json.dumps(dict(job=key, variant=variant, wall_s=wall, **out)))


if __name__ == "__main__":
    main()
