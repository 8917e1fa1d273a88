#!/bin/bash
# Session 39: the XLA programs a cold quick front fit compiles (JAX_LOG_COMPILES=1, an empty
# SNOWJAX_CACHE_DIR), before (b70fe2d, a worktree at /tmp/old) and after; then the counts and
# their compile seconds, split at the persistent cache's 0.1 s threshold (programs below it are
# compiled again in every process). Usage: bash docs/perf/2026-12-25s39_compiles.sh
cd /work/main; D=out/s39/compiles; mkdir -p $D
export JAX_PLATFORMS=cpu JAX_LOG_COMPILES=1
for v in old new; do
  pp=""; [ "$v" = old ] && pp=/tmp/old
  rm -f $D/front_$v.nc; export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  PYTHONPATH=$pp .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', 'front', '--quick', '--no-progress', '--out', '$D/front_$v.nc']; app()" \
    > $D/front_$v.log 2>&1
  rm -rf "$SNOWJAX_CACHE_DIR"
done
.venv/bin/python - $D/front_old.log $D/front_new.log <<'PY'
import re, sys
for f in sys.argv[1:]:
    s = [float(x) for x in re.findall(r"Finished XLA compilation of .*? in ([0-9.e-]+) sec", open(f).read())]
    small = [x for x in s if x < 0.1]
    print(f"{f}: {len(s)} programs, {sum(s):.1f} s; under 0.1 s: {len(small)}, {sum(small):.1f} s; "
          f"from 0.1 s: {len(s) - len(small)}, {sum(s) - sum(small):.1f} s")
PY
