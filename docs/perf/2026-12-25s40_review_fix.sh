#!/bin/bash
# Session 40: the cold quick front at 356bddd (/tmp/w1) against the review's fix (/tmp/w3),
# interleaved: rounds w1, w3, w3, w1, each from an empty SNOWJAX_CACHE_DIR.
# Usage: bash docs/perf/2026-12-25s40_review_fix.sh
cd /work/main; D=out/s40/fix; mkdir -p $D; export JAX_PLATFORMS=cpu
for r in w1:1 w3:1 w3:2 w1:2; do
  v=${r%%:*}; k=${r##*:}; rm -f $D/${v}_r$k.nc
  export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  PYTHONPATH=/tmp/$v /usr/bin/time -f "%e s wall, %M kB peak RSS" .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', 'front', '--quick', '--no-progress', '--out', '$D/${v}_r$k.nc']; app()" > $D/${v}_r$k.log 2>&1
  echo "$v round $k front cold: $(tail -1 $D/${v}_r$k.log)"
  rm -rf "$SNOWJAX_CACHE_DIR"
done
