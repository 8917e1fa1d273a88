"""One-off probe (session 19, docs/PERFORMANCE.md "Threads in the native kernel"): a batch of 8
through the engine's chunk (with its rebuilds) against the same batch's step in a plain
fori_loop (no rebuilds), 7 turns each, us per member-step.

    SNOWJAX_KERNEL_THREADS=1 python docs/perf/2026-12-22_split_probe.py
    SNOWJAX_KERNEL_THREADS=2 python docs/perf/2026-12-22_split_probe.py
"""

import os
import statistics
import time

from snowjax.cli import host_devices

host_devices(1)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from snowjax.params import Config  # noqa: E402
from snowjax.run import RunSpec  # noqa: E402
from snowjax.setup import Start, build_column  # noqa: E402
from snowjax.sweep import BatchEngine  # noqa: E402

cfg = Config(length=3.2, height=2.5, dtype="float32", step_kernel="native")
spec = RunSpec(config=cfg, rule="smooth", width=0.05, start=Start(v_ini=1.0))
eng = BatchEngine(build_column(cfg, 0), spec)
B, S = 8, 300
grid = [(ea, ef) for ea in (0.1, 0.3, 1.0, 3.0, 10.0) for ef in (0.1, 1.0, 10.0)]
g = np.array([grid[k % len(grid)] for k in range(B)])
params = eng.params(g[:, 0], g[:, 1], np.full(B, 0.5))
step = jax.vmap(eng.sim.step_fn, in_axes=(0, 0, None))


def chunk(s):
    return eng.run_chunk(s, params, S)[0]


no_rebuild = jax.jit(lambda s: jax.lax.fori_loop(0, S, lambda k, s: step(s, params, k), s))
s1 = jax.block_until_ready(chunk(eng.init(B)))
jax.block_until_ready(no_rebuild(s1))
ta, tb = [], []
for _ in range(7):
    t = time.perf_counter()
    s1 = jax.block_until_ready(chunk(s1))
    ta.append(time.perf_counter() - t)
    t = time.perf_counter()
    jax.block_until_ready(no_rebuild(s1))
    tb.append(time.perf_counter() - t)


def per(v):
    return statistics.median(v) / (S * B) * 1e6


print(f"chunk {per(ta):.1f}, no-rebuild loop {per(tb):.1f} us per member-step, "
      f"threads={os.environ.get('SNOWJAX_KERNEL_THREADS')}")
