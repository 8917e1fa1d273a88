"""Microseconds per step of the step alone: no rebuilds, no engine, one compiled loop.

    python benchmarks/kernel_loop.py [--kernel native] [--steps 300] [--repeats 15] [--pin 0]

The full-size column of scenario 1 after 0.5 s of flow (as ``step_speed.py``), then
``--steps`` steps of ``step_fn`` of a simulator without automatic rebuilds in one
``lax.fori_loop``, timed ``--repeats`` times in one process. It isolates the step kernel from
the rebuilds and the engine around it. Identical runs differ by about 10 us between
processes, so compare several processes. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kernel", choices=("auto", "native", "xla"), default="native")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--pin", type=int, default=None, metavar="CORE")
    a = ap.parse_args(argv)
    if a.pin is not None:
        os.sched_setaffinity(0, {a.pin})
    import jax
    import numpy as np
    from step_speed import prepared_runner

    from snowjax.step import simulator

    runner, _, _ = prepared_runner(1, "float32", 1000, 0.5, 0, kernel=a.kernel)
    sim = runner.engine.sim
    sim = simulator(sim.system, sim.config, sim.rule, auto_rebuild=False)
    params = jax.tree_util.tree_map(lambda x: x[0], runner.schedule)
    loop = jax.jit(lambda s: jax.lax.fori_loop(0, a.steps, lambda i, s: sim.step_fn(s, params),
                                               s))
    jax.block_until_ready(loop(runner.state))
    runs = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(loop(runner.state))
        runs.append((time.perf_counter() - t0) / a.steps * 1e6)
    med = float(np.median(runs))
    print(f"step alone ({a.kernel}): {med:.1f} us/step (median of {a.repeats} x {a.steps})")
    print(json.dumps({"us_per_step": round(med, 1), "runs": [round(r, 1) for r in runs],
                      "kernel": a.kernel, "steps": a.steps, "pinned_core": a.pin}))


if __name__ == "__main__":
    main()
