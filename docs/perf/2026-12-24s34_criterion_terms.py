# Each rebuild's criterion split into its flowing-pair and ground terms (docs/PERFORMANCE.md, session 34).
# python docs/perf/2026-12-24s34_criterion_terms.py SCENARIO [GROUND_SKIN|none]   (default none; from the repo root)
import os, sys, time
sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
import jax, jax.numpy as jnp, numpy as np
from step_speed import prepared_runner
from snowjax.step import needs_rebuild
scen = int(sys.argv[1])
gs = None if len(sys.argv) < 3 or sys.argv[2] == "none" else float(sys.argv[2])
runner, col, _ = prepared_runner(scen, "float32", 100, 0.5, 0, ground_skin=gs)
sim = runner.engine.sim
st = runner.state
sys_ = col.system
mob = np.asarray(sys_.mobile)
b = sim.builder
yg = float(np.max(np.asarray(st.position)[~mob, 1]))
print("n", mob.size, "fixed", (~mob).sum(), "yg_max", yg, "band_h", b.band_height, "y_off", b.y_offset)
cfg = sim.config
zone_top = yg + cfg.r_max + float(np.max(np.asarray(sys_.radius)[~mob])) + cfg.skin
b_zone = int(np.floor((zone_top + b.y_offset) / b.band_height))
print("b_zone", b_zone)
step = jax.jit(sim.step_fn)
rebuild = jax.jit(sim.rebuild_fn)
params = jax.tree_util.tree_map(lambda x: x[0], runner.schedule)
def terms(s):
    d = np.asarray(s.displacement, np.float64); band = np.asarray(s.band)
    dx = np.where(mob, d[:, 0], 0.)
    nb = b.n_bands
    tot = np.bincount(band, dx, nb); cnt = np.bincount(band, mob.astype(float), nb)
    mean = tot / np.maximum(cnt, 1)
    rx = np.where(mob, d[:, 0] - mean[band], 0.); ry = np.where(mob, d[:, 1], 0.)
    r = np.hypot(rx, ry)
    rmob = r[mob].max()
    occ = cnt > 0
    adj = np.abs(np.diff(mean)); adj = np.max(np.where(occ[1:] & occ[:-1], adj, 0.))
    zone = mob & (band <= b_zone)
    cmg = np.hypot(d[zone, 0], d[zone, 1]).max()
    return 2 * rmob + adj, cmg, float(s.criterion)
n_reb = 0
last = []
for k in range(1000):
    if needs_rebuild(st, sim):
        mm, mg, c = terms(st)
        last.append((k, mm, mg, c))
        st = rebuild(st)
    st = step(st, params)
print("rebuild events (step, c_mm, c_mg, criterion):")
for e in last: print("  %4d  mm %.4f  mg %.4f  crit %.4f" % e)
v = np.asarray(st.velocity); y = np.asarray(st.position)[:, 1]
print("mean vx of zone", v[mob & (np.asarray(st.band) <= b_zone), 0].mean(), "all", v[mob, 0].mean())
