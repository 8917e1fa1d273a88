"""Probe (issue 13, session 28): the full-size fit's start-up before its first iteration, piece
by piece, with warm caches (packing and compiled programs); the calls `snowjax fit front
--warm-from ...` makes, in its order.

    python docs/perf/2026-12-23s28_startup_probe.py out/reproduce_s1/scenario_1.nc
"""

import sys
import time

t0 = time.perf_counter()


def lap(what):
    print(f"{time.perf_counter() - t0:7.2f} s  {what}", flush=True)


from snowjax.cli import host_devices  # noqa: E402

host_devices(2)
from snowjax.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
import jax  # noqa: E402

jax.devices()
lap("jax and its 2 host devices")
from inversion.fit import Evaluator  # noqa: E402
from inversion.profiles import load_default  # noqa: E402

profile = load_default("front")
lap("import inversion.fit, the profile")
from snowjax.cli import fit_settings  # noqa: E402

base, spec = fit_settings(False)
lap("fit_settings (imports snowjax.setup, snowjax.packing)")
from snowjax.io import read_result, warm_start_from_dataset  # noqa: E402

initial = warm_start_from_dataset(read_result(sys.argv[1], attrs=()), sys.argv[1])
lap("the warm state read")
ev = Evaluator(profile, base, spec)
lap("Evaluator (the cached packing, the engine, its first table)")
jax.block_until_ready(ev.warm_states(initial, 8))
lap("8 warm states (the table rebuilt and the history remapped)")
print("jax_md imported:", "jax_md" in sys.modules)
