"""Two members of the fit's engine (fp32, native kernel) for N steps from a warm state; saves the
final states, to compare two trees bit for bit:

    PYTHONPATH=/tmp/old python docs/perf/2026-12-24s29_state_compare.py out/reproduce_s1/scenario_1.nc /tmp/old.npz 2000
    python docs/perf/2026-12-24s29_state_compare.py out/reproduce_s1/scenario_1.nc /tmp/new.npz 2000
"""
import sys, numpy as np, jax
from snowjax.cli import fit_settings
from snowjax.engine import BatchEngine
from snowjax.io import read_result, warm_start_from_dataset
from snowjax.setup import build_column
warm, out, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
base, spec = fit_settings(False)
ws = warm_start_from_dataset(read_result(warm, attrs=()), warm)
eng = BatchEngine(build_column(base.config, base.seed), base)
s = eng.adopt([eng.warm_state(ws)] * 2)
p = eng.params(np.array([0.1, 10.0]), np.array([10.0, 0.1]), np.array([0.5, 0.35]))
s, _ = eng.run_chunk(s, p, n)
np.savez(out, pos=np.asarray(s.position), vel=np.asarray(s.velocity), w=np.asarray(s.angular_velocity),
         bond=np.asarray(s.history.bond), fs=np.asarray(s.history[0]), rb=np.asarray(s.rebuilds))
print("rebuilds", np.asarray(s.rebuilds), "dtype", s.position.dtype)
