#!/bin/bash
# warm front fit, session 37's code (worktree at 9c9b1b4, default cache) against session 38's
# (its cache from docs/perf/2026-12-25s38_main_job.sh), interleaved
cd /work/main
NEWC=/tmp/snowjax_cold.h4yF
for r in 1 2; do
  rm -f out/s38/ab_new$r.nc out/s38/ab_old$r.nc
  SNOWJAX_CACHE_DIR=$NEWC /usr/bin/time -f "new $r %e s %M KB" .venv/bin/snowjax fit front --quick --no-progress --out out/s38/ab_new$r.nc 2>&1 | grep -v "^E1224\|cpu_aot" | tail -1 >> out/s38/ab_front.log
  (cd /tmp/base38 && PYTHONPATH=/tmp/base38 /usr/bin/time -f "old $r %e s %M KB" /work/main/.venv/bin/python -c "from snowjax.cli import app; import sys; sys.argv=['snowjax','fit','front','--quick','--no-progress','--out','/work/main/out/s38/ab_old$r.nc']; app()" 2>&1 | grep -v "^E1224\|cpu_aot" | tail -1 >> /work/main/out/s38/ab_front.log)
done
echo done >> out/s38/ab_front.log
