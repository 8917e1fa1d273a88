#!/bin/bash
# Session 40: the README's main job (fit front --quick, then fit tail --quick, from one empty
# SNOWJAX_CACHE_DIR: a fresh machine) before (6b4178e, a worktree at /tmp/w0) and after the
# host-array change (356bddd, /tmp/w1), interleaved: rounds old, new, new, old.
# (python -P: the working directory is not put first on sys.path, so PYTHONPATH picks the tree)
# Usage: git worktree add /tmp/w0 6b4178e; git worktree add /tmp/w1 356bddd;
#        bash docs/perf/2026-12-25s40_main_job.sh
cd /work/main
D=out/s40/ab; mkdir -p $D
export JAX_PLATFORMS=cpu
run() {  # run VERSION ROUND
  local v=$1 r=$2 pp=/tmp/w0
  [ "$v" = new ] && pp=/tmp/w1
  export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  for t in front tail; do
    rm -f $D/${v}_r${r}_${t}.nc
    PYTHONPATH=$pp /usr/bin/time -v .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', '$t', '--quick', '--no-progress', '--out', '$D/${v}_r${r}_${t}.nc']; app()" \
      > $D/${v}_r${r}_${t}.log 2>&1
    echo "$v round $r $t cold: $(grep -h 'Elapsed' $D/${v}_r${r}_${t}.log | awk '{print $NF}')" \
         "wall, $(grep -h 'Maximum resident' $D/${v}_r${r}_${t}.log | awk '{print $NF}') kB peak RSS"
  done
  rm -rf "$SNOWJAX_CACHE_DIR"
}
date
run old 1; run new 1; run new 2; run old 2
date
