"""Sweep throughput: microseconds per member-step for batch sizes 1, 2, 4, 8 (one program per
batch, split over the local devices), and the one-by-one figure (the plain simulator).

    python benchmarks/sweep_speed.py [--dtype float32] [--steps 500] [--repeats 3]
        [--batches 1,2,4,8] [--length 3.2 --height 2.5] [--cpu-devices 2]
        [--kernel-threads 1,2]

Method: one packing (``build_column``, seed 0) and scenario-1-like start (v_ini = 1 m/s), members
on an (eta_a, eta_f) grid with mu_g = 0.5, smooth rule (w = 0.05). After a warm-up chunk
(compilation + ``--steps`` steps), ``--repeats`` chunks of ``--steps`` steps are timed and the
median is reported; rebuilds happen inside the timed chunks when any member needs one. With
``--kernel-threads``, each batch is also timed with the native kernel on each of those thread
counts (``snowjax.native.threads``), the counts taking turns within every repeat so that the
machine's drift falls on all of them alike. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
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
    ap.add_argument("--kernel-threads", default="",
                    help="comma-separated thread counts of the native kernel to compare "
                         "(default: only snowjax.native.threads())")
    a = ap.parse_args(argv)
    from snowjax.cli import host_devices

    host_devices(a.cpu_devices)  # before JAX's backend starts
    import jax
    import jax.numpy as jnp
    import numpy as np

    from snowjax import native

    default_threads = native.threads()
    counts = sorted({default_threads, *(int(x) for x in a.kernel_threads.split(",") if x)})
    if counts[0] < 1:
        ap.error(f"--kernel-threads: thread counts must be >= 1, got {a.kernel_threads!r}")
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
    engines = {c: BatchEngine(col, spec) for c in counts}  # one compiled chunk per count
    engine = engines[default_threads]
    grid = [(ea, ef) for ea in (0.1, 0.3, 1.0, 3.0, 10.0) for ef in (0.1, 1.0, 10.0)]
    n = int(col.system.radius.shape[0])

    def timed_turns(fns, states):
        """Median seconds of each fn over the repeats, the fns taking turns."""
        ts = {key: [] for key in fns}
        for key, fn in fns.items():  # warm-up: compile (under its thread count) + one chunk
            with _threads(key):
                states[key] = fn(states[key])
            jax.block_until_ready(states[key])
        for _ in range(a.repeats):
            for key, fn in fns.items():
                t = time.perf_counter()
                states[key] = fn(states[key])
                jax.block_until_ready(states[key])
                ts[key].append(time.perf_counter() - t)
        return {key: statistics.median(v) for key, v in ts.items()}, states

    per_batch, by_threads = {}, {c: {} for c in counts}
    for b in (int(x) for x in a.batches.split(",")):
        g = np.array([grid[k % len(grid)] for k in range(b)])
        params = engine.params(g[:, 0], g[:, 1], np.full(b, 0.5))
        fns = {c: (lambda s, e=e, p=params: e.run_chunk(s, p, a.steps)[0])
               for c, e in engines.items()}
        ts, states = timed_turns(fns, {c: e.init(b) for c, e in engines.items()})
        for c in counts:
            by_threads[c][b] = ts[c] / (a.steps * b) * 1e6
        per_batch[b] = by_threads[default_threads][b]
        failed = int(np.asarray(states[default_threads].error).astype(bool).sum())
        print(f"batch {b}: {per_batch[b]:.1f} us per member-step ({failed} failed)"
              + "".join(f"; {by_threads[c][b]:.1f} on {c} kernel threads"
                        for c in counts if c != default_threads), file=sys.stderr)
    # one by one: the plain simulator, its own lax.cond rebuilds, one member
    sim = simulator(col.system, cfg, engine.rule)
    p1 = jax.tree_util.tree_map(lambda v: v[0], engine.params([1.0], [1.0], [0.5]))
    run = jax.jit(lambda s: jax.lax.fori_loop(0, a.steps, lambda k, s: sim.step_fn(s, p1), s))
    t1, _ = timed_turns({default_threads: run}, {default_threads: engine.start})
    single = t1[default_threads] / a.steps * 1e6
    line = {
        "us_per_member_step": {str(k): round(v, 2) for k, v in per_batch.items()},
        "one_by_one_us_per_member_step": round(single, 2),
        "speedup_vs_one_by_one": {str(k): round(single / v, 3) for k, v in per_batch.items()},
        "particle_steps_per_s": {str(k): round(n / (v * 1e-6)) for k, v in per_batch.items()},
        "particles": n, "dtype": a.dtype, "devices": len(jax.devices()),
        "steps": a.steps, "repeats": a.repeats, "pack_s": round(pack_s, 1),
        "target_batch8_us_per_member_step": 40.0,
        "kernel": step_kernel(cfg, engine.rule),
        "kernel_threads": default_threads,
    }
    if len(counts) > 1:
        line["us_per_member_step_by_kernel_threads"] = {
            str(c): {str(k): round(v, 2) for k, v in by_threads[c].items()} for c in counts}
    del jnp
    print(json.dumps(line))


@contextlib.contextmanager
def _threads(count: int):
    """``$SNOWJAX_KERNEL_THREADS`` set to ``count`` (read when a chunk is compiled)."""
    from snowjax import native

    old = os.environ.get(native.THREADS_ENV)
    os.environ[native.THREADS_ENV] = str(count)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(native.THREADS_ENV, None)
        else:
            os.environ[native.THREADS_ENV] = old


if __name__ == "__main__":
    main()
