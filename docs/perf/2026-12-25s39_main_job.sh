#!/bin/bash
# Session 39: the README's main job (fit front --quick, fit tail --quick) before (b70fe2d, a
# worktree at /tmp/old) and after this session's start-up and compile changes, interleaved:
# round 1 old then new, round 2 new then old. Each version: front and tail from an empty
# SNOWJAX_CACHE_DIR (a fresh machine), then the front again on that warm cache.
# (python -P: the working directory is not put first on sys.path, so PYTHONPATH picks the tree)
# Usage: git worktree add /tmp/old b70fe2d; bash docs/perf/2026-12-25s39_main_job.sh
cd /work/main
D=out/s39/ab; mkdir -p $D
export JAX_PLATFORMS=cpu
run() {  # run VERSION ROUND
  local v=$1 r=$2 pp=""
  [ "$v" = old ] && pp=/tmp/old
  export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  for job in front:cold tail:cold front:warm; do
    t=${job%%:*}; c=${job##*:}
    PYTHONPATH=$pp /usr/bin/time -v .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', '$t', '--quick', '--no-progress', '--out', '$D/${v}_r${r}_${t}_${c}.nc']; app()" \
      > $D/${v}_r${r}_${t}_${c}.log 2>&1
    echo "$v round $r $t $c: $(grep -h 'Elapsed' $D/${v}_r${r}_${t}_${c}.log | awk '{print $NF}')" \
         "wall, $(grep -h 'Maximum resident' $D/${v}_r${r}_${t}_${c}.log | awk '{print $NF}') kB peak RSS"
  done
  rm -rf "$SNOWJAX_CACHE_DIR"
}
date
run old 1; run new 1; run new 2; run old 2
date
