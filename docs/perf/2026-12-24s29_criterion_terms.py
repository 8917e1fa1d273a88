"""Steps from a build until today's criterion and a per-band one reach the default trigger (0.018 m).

The fit's engine with a large skin (0.08 m, so it does not rebuild), one member:

    python docs/perf/2026-12-24s29_criterion_terms.py out/reproduce_s1/scenario_1.nc 0.1 10 0.5 200
"""
import sys, dataclasses
import jax, numpy as np
from snowjax.cli import fit_settings
from snowjax.engine import BatchEngine
from snowjax.io import read_result, warm_start_from_dataset
from snowjax.setup import build_column
warm, ea, ef, mg = sys.argv[1], *map(float, sys.argv[2:5])
nsteps = int(sys.argv[5])
base, spec = fit_settings(False)
base = dataclasses.replace(base, config=dataclasses.replace(base.config, skin=0.08))
ws = warm_start_from_dataset(read_result(warm, attrs=()), warm)
column = build_column(base.config, base.seed)
eng = BatchEngine(column, base)
s = eng.adopt([eng.warm_state(ws)])
p = eng.params(np.array([ea]), np.array([ef]), np.array([mg]))
s, _ = eng.run_chunk(s, p, 500)
mob = np.asarray(eng.system.mobile)
nb = eng.sim.builder.n_bands
trig = 0.75 * 0.024
def crits(d, band):
    dx = np.where(mob, d[:, 0], 0.0)
    tot = np.bincount(band, dx, nb); cnt = np.bincount(band, mob.astype(float), nb)
    mean = tot / np.maximum(cnt, 1)
    rx = dx - mean[band]; ry = np.where(mob, d[:, 1], 0.0)
    r = np.hypot(rx, ry)
    rm, rf = r[mob].max(), r[~mob].max()
    occ = np.bincount(band, np.ones_like(dx), nb) > 0
    a = np.abs(np.diff(mean)); adj = np.max(np.where(occ[1:] & occ[:-1], a, 0), initial=0)
    old = max(2 * rm, rm + rf) + adj
    Rb = np.zeros(nb); np.maximum.at(Rb, band[mob], r[mob])
    occm = cnt > 0
    same = 2 * Rb.max()
    pair = np.where(occm[1:] & occm[:-1], Rb[1:] + Rb[:-1] + a, 0).max()
    vert = 2 * np.abs(ry).max()
    fb = np.unique(band[~mob]); near = np.isin(band, np.concatenate([fb - 1, fb, fb + 1])) & mob
    D = np.hypot(d[:, 0], d[:, 1])
    G = D[near].max() if near.any() else 0.0
    new = max(same, pair, vert, G)
    return old, new, dict(same=same, pair=pair, vert=vert, G=G)
for rep in range(3):
    s = eng.sim.rebuild_fn(jax.tree_util.tree_map(lambda x: x[0], s))
    s = jax.tree_util.tree_map(lambda x: x[None], s)
    t_old = t_new = None
    for k in range(1, nsteps + 1):
        s, _ = eng.run_chunk(s, p, 1)
        old, new, parts = crits(np.asarray(s.displacement[0], float), np.asarray(s.band[0]))
        if t_old is None and old >= trig: t_old = k; po = parts
        if t_new is None and new >= trig: t_new = k; pn = parts; break
    print(f"steps to trigger: old {t_old}, per-band {t_new}; at the new trigger {pn}", flush=True)
