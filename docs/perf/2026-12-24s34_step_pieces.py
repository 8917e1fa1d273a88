# Rebuild and rebuild-free step times of one scenario, pinned to core 1 (docs/PERFORMANCE.md, session 34).
# python docs/perf/2026-12-24s34_step_pieces.py SCENARIO [GROUND_SKIN|none]   (from the repo root)
import sys, time, os
sys.path.insert(0, os.getcwd() + "/benchmarks")
os.sched_setaffinity(0, {1})
import jax, jax.numpy as jnp, numpy as np
from step_speed import prepared_runner
kw = {} if len(sys.argv) < 3 else {"ground_skin": None if sys.argv[2] == "none" else float(sys.argv[2])}
runner, col, _ = prepared_runner(int(sys.argv[1]), "float32", 200, 0.5, 0, **kw)
sim = runner.engine.sim
params = jax.tree_util.tree_map(lambda x: x[0], runner.schedule)
st = runner.state
if st.position.ndim == 3:
    st = jax.tree_util.tree_map(lambda x: x[0], st)
reb = jax.jit(sim.rebuild_fn)
steps = jax.jit(lambda s: jax.lax.fori_loop(0, 500, lambda i, s: sim.step_fn(s, params), s))
s2 = reb(st); jax.block_until_ready(s2.position)
s3 = steps(s2); jax.block_until_ready(s3.position)
for rep in range(3):
    t0 = time.perf_counter()
    for _ in range(50): s2 = reb(st)
    jax.block_until_ready(s2.position); tr = (time.perf_counter() - t0) / 50 * 1e6
    t0 = time.perf_counter(); s3 = steps(s2); jax.block_until_ready(s3.position)
    ts = (time.perf_counter() - t0) / 500 * 1e6
    print(f"rebuild {tr:.0f} us, step {ts:.2f} us, rebuilds in 500: {int(s3.rebuilds - s2.rebuilds)}", flush=True)
