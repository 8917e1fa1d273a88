#!/bin/bash
# Session 39: docs/perf/2026-12-25s39_table_compile.py before (b70fe2d, /tmp/old) and after
# (the working tree), interleaved over two rounds, each from an empty cache; then the tables
# compared leaf by leaf. Usage: bash docs/perf/2026-12-25s39_table_compile.sh
cd /work/main; D=out/s39/table; mkdir -p $D
export JAX_PLATFORMS=cpu
for r in 1 2; do
  for v in old new; do
    pp=""; [ "$v" = old ] && pp=/tmp/old
    export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
    echo "$v round $r: $(PYTHONPATH=$pp .venv/bin/python -P docs/perf/2026-12-25s39_table_compile.py \
      $D/$v.npz 2>&1 | grep -v '^E1224\|cpu_aot')"
    rm -rf "$SNOWJAX_CACHE_DIR"
  done
done
.venv/bin/python -c "
import numpy as np; a, b = np.load('$D/old.npz'), np.load('$D/new.npz')
print('tables equal leaf by leaf:', len(a.files) == len(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files))"
