"""Session 40: the XLA programs one packing-term call compiles (the quick front's settings, its
own packing and packing 1 from their shipped flows, 0.2 s + 0.2 s of flow), by program and by
the snowjax / inversion line that asked for it. Run from an empty cache:

    SNOWJAX_CACHE_DIR=$(mktemp -d) PYTHONPATH=/tmp/w0 python -P docs/perf/2026-12-25s40_packing_programs.py
"""
import collections, dataclasses, logging, os, re, sys, time, traceback
os.environ.setdefault("JAX_PLATFORMS", "cpu")
import jax
jax.config.update("jax_log_compiles", True)
import numpy as np
from snowjax.cli import fit_settings
sites = collections.Counter(); progs = collections.Counter(); secs = collections.Counter()
class H(logging.Handler):
    def emit(self, rec):
        msg = rec.getMessage()
        m = re.search(r"Finished XLA compilation of (\S+) in ([0-9.e-]+) sec", msg)
        if not m: return
        progs[m.group(1)] += 1; secs[m.group(1)] += float(m.group(2))
        st = [f for f in traceback.extract_stack() if ("/snowjax/" in f.filename or "/inversion/" in f.filename)]
        where = f"{os.path.basename(st[-1].filename)}:{st[-1].lineno} {st[-1].line}" if st else "?"
        sites[(m.group(1), where)] += 1
h = H(); h.setLevel(logging.DEBUG)
for name in ("jax._src.interpreters.pxla", "jax._src.dispatch", "jax._src.compiler"):
    lg = logging.getLogger(name); lg.addHandler(h); lg.setLevel(logging.DEBUG); lg.propagate = False
from inversion.fit import Evaluator
from inversion.packings import packing_profiles
from inversion.profiles import load_default
from inversion.quick_start import quick_initial
from inversion.coordinates import to_unconstrained
from snowjax.setup import column_from_state
target = sys.argv[1] if len(sys.argv) > 1 else "front"
base, spec = fit_settings(True, target)
spec = dataclasses.replace(spec, packings=(1,))
ws0 = quick_initial(target, 0)
col = column_from_state(base.config, ws0, 0)
t0 = time.perf_counter()
ev = Evaluator(load_default(target), base, spec, column=col)
print(f"fit evaluator {time.perf_counter() - t0:.2f} s, {sum(progs.values())} programs")
progs.clear(); sites.clear(); secs.clear()
u = to_unconstrained(np.array(spec.starts[0], float))
t0 = time.perf_counter()
out = packing_profiles(ev, u, dataclasses.replace(spec, spinup=0.2, average=0.2), ws0, {1: quick_initial(target, 1)})
print(f"packing_profiles {time.perf_counter() - t0:.2f} s, {sum(progs.values())} programs, {sum(secs.values()):.2f} s compiling; loss {out[0]}")
for (p, w), n in sorted(sites.items(), key=lambda x: -x[1])[:60]:
    print(f"{n:4d} {p:28s} {w[:110]}")
