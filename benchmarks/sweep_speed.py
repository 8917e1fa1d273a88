"""Sweep throughput: microseconds per member-step for batch sizes 1, 2, 4, 8 (one program per
batch, split over the local devices), and the one-by-one figure (the plain simulator).

    python benchmarks/sweep_speed.py [--dtype float32] [--steps 500] [--repeats 3]
        [--batches 1,2,4,8] [--length 3.2 --height 2.5] [--cpu-devices 2]

Method: one packing (``build_column``, seed 0) and scenario-1-like start (v_ini = 1 m/s), members
on an (eta_a, eta_f) grid with mu_g = 0.5, smooth rule (w = 0.05). After a warm-up chunk
(compilation + ``--steps`` steps), ``--repeats`` chunks of ``--steps`` steps are timed and the
median is reported; rebuilds happen inside the timed chunks when any member needs one. The last
line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batches", default="1,2,4,8")
    ap.add_argument("--length", type=float, default=3.2)
    ap.add_argument("--height", type=float, default=2.5)
    ap.add_argument("--cpu-devices", type=int, default=2)
    ap.add_argument("--kernel", default="auto", choices=["auto", "native", "xla"],
                    help="Config.step_kernel (default auto: native where it builds)")
    a = ap.parse_args(argv)
    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)  # before JAX's backend starts
    import jax
    import jax.numpy as jnp
    import numpy as np

    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from snowjax.params import Config
    from snowjax.run import RunSpec
    from snowjax.setup import Start, build_column
    from snowjax.step import simulator, step_kernel
    from snowjax.sweep import BatchEngine

    cfg = Config(length=a.length, height=a.height, dtype=a.dtype, step_kernel=a.kernel)
    spec = RunSpec(config=cfg, rule="smooth", width=0.05, start=Start(v_ini=1.0))
    t0 = time.perf_counter()
    col = build_column(cfg, 0)
    pack_s = time.perf_counter() - t0
    engine = BatchEngine(col, spec)
    grid = [(ea, ef) for ea in (0.1, 0.3, 1.0, 3.0, 10.0) for ef in (0.1, 1.0, 10.0)]
    n = int(col.system.radius.shape[0])

    def timed(fn, state):
        state = fn(state)  # warm-up: compile + one chunk
        jax.block_until_ready(state)
        ts = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            state = fn(state)
            jax.block_until_ready(state)
            ts.append(time.perf_counter() - t)
        return statistics.median(ts), state

    per_batch = {}
    for b in (int(x) for x in a.batches.split(",")):
        g = np.array([grid[k % len(grid)] for k in range(b)])
        params = engine.params(g[:, 0], g[:, 1], np.full(b, 0.5))
        t, st = timed(lambda s, p=params: engine.run_chunk(s, p, a.steps)[0], engine.init(b))
        per_batch[b] = t / (a.steps * b) * 1e6
        print(f"batch {b}: {per_batch[b]:.1f} us per member-step "
              f"({int(np.asarray(st.error).astype(bool).sum())} failed)", file=sys.stderr)
    # one by one: the plain simulator, its own lax.cond rebuilds, one member
    sim = simulator(col.system, cfg, engine.rule)
    p1 = jax.tree_util.tree_map(lambda v: v[0], engine.params([1.0], [1.0], [0.5]))
    run = jax.jit(lambda s: jax.lax.fori_loop(0, a.steps, lambda k, s: sim.step_fn(s, p1), s))
    t1, _ = timed(run, engine.start)
    single = t1 / a.steps * 1e6
    line = {
        "us_per_member_step": {str(k): round(v, 2) for k, v in per_batch.items()},
        "one_by_one_us_per_member_step": round(single, 2),
        "speedup_vs_one_by_one": {str(k): round(single / v, 3) for k, v in per_batch.items()},
        "particle_steps_per_s": {str(k): round(n / (v * 1e-6)) for k, v in per_batch.items()},
        "particles": n, "dtype": a.dtype, "devices": len(jax.devices()),
        "steps": a.steps, "repeats": a.repeats, "pack_s": round(pack_s, 1),
        "target_batch8_us_per_member_step": 40.0,
        "kernel": step_kernel(cfg, engine.rule),
    }
    del jnp
    print(json.dumps(line))


if __name__ == "__main__":
    main()
