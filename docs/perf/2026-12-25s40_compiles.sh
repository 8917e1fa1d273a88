#!/bin/bash
# Session 40: the XLA programs a cold quick front fit compiles (JAX_LOG_COMPILES=1, an empty
# SNOWJAX_CACHE_DIR) before (6b4178e, /tmp/w0) and after the host-array change (356bddd,
# /tmp/w1), as in 2026-12-25s39_compiles.sh. Usage: bash docs/perf/2026-12-25s40_compiles.sh
cd /work/main; D=out/s40/compiles; mkdir -p $D
export JAX_PLATFORMS=cpu JAX_LOG_COMPILES=1
for v in w0 w1; do
  rm -f $D/front_$v.nc; export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  PYTHONPATH=/tmp/$v .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', 'front', '--quick', '--no-progress', '--out', '$D/front_$v.nc']; app()" \
    > $D/front_$v.log 2>&1
  rm -rf "$SNOWJAX_CACHE_DIR"
done
.venv/bin/python - $D/front_w0.log $D/front_w1.log <<'PY'
import re, sys
for f in sys.argv[1:]:
    s = [float(x) for x in re.findall(r"Finished XLA compilation of .*? in ([0-9.e-]+) sec", open(f).read())]
    small = [x for x in s if x < 0.1]
    print(f"{f}: {len(s)} programs, {sum(s):.1f} s; under 0.1 s: {len(small)}, {sum(small):.1f} s; "
          f"from 0.1 s: {len(s) - len(small)}, {sum(s) - sum(small):.1f} s")
PY
