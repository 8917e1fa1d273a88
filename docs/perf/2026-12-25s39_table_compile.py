"""Session 39: the contact table's first calls (compile + run) and second calls (run) on the
quick column at the shipped front state, and the tables themselves for an old/new comparison.

    SNOWJAX_CACHE_DIR=$(mktemp -d) JAX_PLATFORMS=cpu \
        python -P docs/perf/2026-12-25s39_table_compile.py OUT.npz

(run once per tree, PYTHONPATH picking it; docs/perf/2026-12-25s39_table_compile.sh)
"""
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from inversion.quick_start import quick_initial, quick_start_spec
from snowjax.setup import column_from_state
from snowjax.table import bonded_rows_of_pairs, table_builder

cfg = quick_start_spec("front").config
ws = quick_initial("front")
col = column_from_state(cfg, ws, 0)
b = table_builder(cfg, col.system.radius, col.system.mass, col.system.mobile)
pos = jnp.asarray(ws.position, jnp.dtype(cfg.dtype))
bonded = bonded_rows_of_pairs(ws.pairs, ws.history.bond, b.n_rows, b.n_total)


def timed(f):
    t = time.perf_counter()
    out = jax.block_until_ready(f())
    return out, time.perf_counter() - t


table, a1 = timed(lambda: b.allocate(pos))
_, a2 = timed(lambda: b.allocate(pos))
again, r1 = timed(lambda: b.rebuild(pos, table, bonded))
_, r2 = timed(lambda: b.rebuild(pos, table, bonded))
np.savez(sys.argv[1], *[np.asarray(x) for x in jax.tree_util.tree_leaves((table, again))])
print(f"allocate: first {a1:.2f} s, second {a2:.3f} s; rebuild (bonded rows): first {r1:.2f} s, "
      f"second {r2:.3f} s")
