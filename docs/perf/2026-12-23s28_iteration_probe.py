"""Probe (issue 13, session 28): one fit iteration's batch outside the fit, timed.

Eight members (four around the front fit's best point, four around start 1, 0.15 u of noise)
from scenario 1's steady state, 0.1 s of relaxation and an AVERAGE s average (default 2.0): the
first call compiles, the second is timed, and its stepping (the chunks) is split from the rest.

    python docs/perf/2026-12-23s28_iteration_probe.py out/reproduce_s1/scenario_1.nc [AVERAGE]
"""

import dataclasses
import sys
import time

from snowjax.cli import fit_settings, host_devices

host_devices(2)
from snowjax.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
import numpy as np  # noqa: E402

from inversion.coordinates import to_unconstrained  # noqa: E402
from inversion.fit import Evaluator  # noqa: E402
from inversion.profiles import load_default  # noqa: E402
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402

warm = sys.argv[1]
average = float(sys.argv[2]) if len(sys.argv) > 2 else 2.0
base, spec = fit_settings(False)
spec = dataclasses.replace(spec, average=average)
ini = warm_start_from_dataset(read_result(warm, attrs=()), warm)
ev = Evaluator(load_default("front"), base, spec)
states = ev.warm_states(ini, 8)
rng = np.random.default_rng(0)
u = to_unconstrained(np.array([[0.161, 13.3, 0.598]] * 4 + [[0.3, 3.0, 0.4]] * 4),
                     spec.mu_bounds) + 0.15 * rng.standard_normal((8, 3))
for call in ("first (compiles)", "second"):
    t, c0 = time.perf_counter(), getattr(ev, "chunk_wall", float("nan"))
    losses, _, states, err = ev(u, states, 0.1)
    wall = time.perf_counter() - t
    print(f"{call} call: {wall:.2f} s, of it chunks {getattr(ev, 'chunk_wall', np.nan) - c0:.2f}"
          f" s; chi2 {np.round(losses, 3).tolist()}, errors {np.asarray(err).tolist()}",
          flush=True)
