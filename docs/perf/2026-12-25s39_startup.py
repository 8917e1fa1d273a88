"""Session 39: what a fresh machine's quick fit paid before its first iteration for the column.

Times, in one process on an empty SNOWJAX_CACHE_DIR: packing the quick column (seed 0) with
build_column (FIRE growth and relaxation, what the fit ran before this session), then the same
column from the shipped warm state with column_from_state (what it runs now).

    SNOWJAX_CACHE_DIR=$(mktemp -d) JAX_PLATFORMS=cpu python docs/perf/2026-12-25s39_startup.py
"""
import time

from inversion.quick_start import quick_initial, quick_start_spec
from snowjax.setup import build_column, column_from_state

config = quick_start_spec("front").config
t = time.perf_counter()
packed = build_column(config, seed=0)
t_pack = time.perf_counter() - t
ws = quick_initial("front")
t = time.perf_counter()
col = column_from_state(config, ws, seed=0)
t_state = time.perf_counter() - t
same = bool((packed.system.radius == col.system.radius).all())
print(f"build_column (FIRE, cold cache): {t_pack:.1f} s; column_from_state: {t_state:.2f} s; "
      f"{col.n_mobile} flowing disks, the same radii: {same}")
