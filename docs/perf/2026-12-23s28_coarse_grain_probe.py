"""Probe (issue 13, session 28): coarse-graining one member's 50 frames of the front fit's flow
(snowjax.recording.coarse_grain_frames), the median of 3 calls after one that compiles.

    python docs/perf/2026-12-23s28_coarse_grain_probe.py out/reproduce_s1/scenario_1.nc
"""

import os
import sys
import time

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax  # noqa: E402
import numpy as np  # noqa: E402

from snowjax.cli import fit_settings  # noqa: E402
from snowjax.engine import BatchEngine  # noqa: E402
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402
from snowjax.recording import coarse_grain_frames  # noqa: E402
from snowjax.setup import build_column  # noqa: E402

base, _ = fit_settings(False)
ws = warm_start_from_dataset(read_result(sys.argv[1], attrs=()), sys.argv[1])
eng = BatchEngine(build_column(base.config, base.seed), base)
states = eng.adopt([eng.warm_state(ws)] * 2)
params = eng.params(np.full(2, 0.16), np.full(2, 13.0), np.full(2, 0.6))
frames = []
for _ in range(50):  # a frame every 20 steps
    states, _ = eng.run_chunk(states, params, 20)
    snap = jax.tree_util.tree_map(np.asarray, eng.snapshots(states, params))
    frames.append(jax.tree_util.tree_map(lambda x: x[0].copy(), snap))
coarse_grain_frames(frames, eng.config)
ts = []
for _ in range(3):
    t = time.perf_counter()
    prof = coarse_grain_frames(frames, eng.config)
    ts.append(time.perf_counter() - t)
print(f"coarse_grain_frames, 50 frames of one member: median {np.median(ts):.3f} s "
      f"(runs {', '.join(f'{x:.3f}' for x in ts)}); flow height {prof.flow_height:.3f} m, "
      f"max volume fraction {np.nanmax(prof.volume_fraction):.4f}")
