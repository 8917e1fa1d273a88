#!/bin/bash
# Session 39: the main job with the packing term's packings one after another on one device
# (45f5f19, a worktree at /tmp/mid) and side by side, one thread per device (the next commit),
# interleaved: round 1 mid then new, round 2 new then mid; each version runs the front and the
# tail from an empty SNOWJAX_CACHE_DIR. (python -P: PYTHONPATH picks the tree, not the cwd.)
# Usage: git worktree add /tmp/mid 45f5f19; bash docs/perf/2026-12-25s39_packing_threads.sh
cd /work/main
D=out/s39/threads; mkdir -p $D
export JAX_PLATFORMS=cpu
run() {  # run VERSION ROUND
  local v=$1 r=$2 pp=""
  [ "$v" = mid ] && pp=/tmp/mid
  export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
  for t in front tail; do
    PYTHONPATH=$pp /usr/bin/time -v .venv/bin/python -P -c "import sys; from snowjax.cli import app; \
sys.argv = ['snowjax', 'fit', '$t', '--quick', '--no-progress', '--out', '$D/${v}_r${r}_${t}.nc']; app()" \
      > $D/${v}_r${r}_${t}.log 2>&1
    echo "$v round $r $t cold: $(grep -h 'Elapsed' $D/${v}_r${r}_${t}.log | awk '{print $NF}')" \
         "wall, $(grep -h 'Maximum resident' $D/${v}_r${r}_${t}.log | awk '{print $NF}') kB peak RSS"
  done
  rm -rf "$SNOWJAX_CACHE_DIR"
}
date
run mid 1; run new 1; run new 2; run mid 2
date
