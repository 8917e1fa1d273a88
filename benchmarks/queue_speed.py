"""Work queue against fixed batches when members finish at different times.

    python benchmarks/queue_speed.py [--members 8] [--batch 4] [--repeats 3] [--t-max 6]
        [--order interleaved|ascending]

A Fig 7a-like sweep (eta_a = 10, eta_f = 0.1, V_ini = 0) over ``--members`` ground frictions
from 0.02 to 0.5 on the quick column (0.96 m x 0.8 m): members at high mu_g stop and are declared
steady early (two steady windows of 0.5 s), members at low mu_g flow until ``--t-max``. Member
order: ``interleaved`` (low and high mu_g alternate, as slow and fast members mix in a grid) or
``ascending`` (the slow members first: the queue's worst case, where the slots that free up
early only serve the fast members and the chunk count equals the fixed batches'). Each
sweep runs with :func:`snowjax.sweep.run_sweep` twice, ``queue=True`` (a slot is refilled when
its member finishes) and ``queue=False`` (each batch runs until its slowest member is done), on
the same packing and compiled engine; the order of the two alternates between repeats. Prints
the median wall time of each and their ratio, the member-steps each ran, and one JSON line.
The two give each member the same procedure (steady test, then its own recording), so their
per-member results agree up to the batch composition's rounding.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--t-max", type=float, default=6.0)
    ap.add_argument("--order", default="interleaved", choices=["interleaved", "ascending"])
    a = ap.parse_args(argv)
    from snowjax.cli import quick_spec
    from snowjax.run import RunSpec
    from snowjax.setup import Start, build_column
    from snowjax.sweep import SweepSpec, run_sweep

    base = quick_spec(RunSpec(start=Start(v_ini=0.0), rule="exact", name="queue benchmark"))
    base = dataclasses.replace(base, t_min=0.5, t_max=a.t_max, steady_window=0.5,
                               record_duration=0.5)
    mus = [float(m) for m in np.round(np.linspace(0.02, 0.5, a.members), 3)]
    if a.order == "interleaved":
        mus = [m for pair in zip(mus[:a.members // 2], mus[::-1][:a.members // 2], strict=True)
               for m in pair] + (mus[a.members // 2:a.members // 2 + 1] if a.members % 2 else [])
    mus = tuple(mus)
    sw = SweepSpec((10.0,), (0.1,), mus, base=base, batch_size=a.batch)
    column = build_column(base.config, base.seed)
    # warm-up, untimed: both paths once on a short version (the eager slot updates compile once
    # per process; each run_sweep call compiles its own chunk, in both modes alike)
    short = dataclasses.replace(sw, base=dataclasses.replace(
        base, t_min=0.2, t_max=0.2, steady_window=0.2, record_duration=0.1))
    for queue in (True, False):
        run_sweep(short, column=column, queue=queue)
    walls = {True: [], False: []}
    steps = {}
    for r in range(a.repeats):
        for queue in ((True, False) if r % 2 == 0 else (False, True)):
            t0 = time.perf_counter()
            ds = run_sweep(sw, column=column, queue=queue)
            walls[queue].append(time.perf_counter() - t0)
            steps[queue] = int(ds["steps"].values.sum())
            print(f"repeat {r + 1} {'queue' if queue else 'fixed'}: {walls[queue][-1]:.1f} s, "
                  f"member steps {steps[queue]}, steady members "
                  f"{int((ds['status'].values == 'complete').sum())}/{a.members}", flush=True)
    q, f = statistics.median(walls[True]), statistics.median(walls[False])
    print(f"median wall: queue {q:.1f} s, fixed batches {f:.1f} s, fixed / queue = {f / q:.2f}")
    print(json.dumps({
        "benchmark": "queue_speed", "members": a.members, "batch": a.batch, "t_max": a.t_max,
        "order": a.order, "particles": int(column.n_mobile), "mu_g": list(mus),
        "repeats": a.repeats,
        "queue_wall_s": round(q, 2), "fixed_wall_s": round(f, 2),
        "fixed_over_queue": round(f / q, 3), "member_steps_queue": steps[True],
        "member_steps_fixed": steps[False]}), flush=True)


if __name__ == "__main__":
    main()
