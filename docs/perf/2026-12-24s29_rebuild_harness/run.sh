# Times the native rebuild (snowjax/native/rebuild.cc or another copy) alone on dumped states.
#   python docs/perf/2026-12-24s29_rebuild_harness/dump.py out/reproduce_s1/scenario_1.nc 0.1 10 0.5 /tmp/rb/front
#   python docs/perf/2026-12-24s29_rebuild_harness/dump.py out/reproduce_s1/scenario_7.nc 10 0.1 0.35 /tmp/rb/tail
#   bash docs/perf/2026-12-24s29_rebuild_harness/run.sh SOURCE.cc TAG /tmp/rb
# prints the median and fastest of 200 calls, pinned to core 1, and writes the outputs to
# /tmp/rb/{front,tail}_out_TAG.bin (cmp two tags to check that they build the same table)
SRC=$1; TAG=$2; DIR=${3:-/tmp/rb}; HERE=$(cd "$(dirname "$0")" && pwd)
INC=$(python -c "import jax; print(jax.ffi.include_dir())")
g++ -O3 -march=native -ffp-contract=off -fno-math-errno -fno-trapping-math -fopenmp-simd -std=c++17 -w \
  -I "$INC" -DREBUILD_SRC="\"$(realpath "$SRC")\"" "$HERE/harness.cc" -o "$DIR/harness_$TAG" || exit 1
for f in front tail; do
  M=$(python -c "import json; m=json.load(open('$DIR/${f}_meta.json')); print(m['n'], m['K'], m['Kr'], m['R'], m['n_cx'], m['n_cy'], m['cap'], repr(m['cell_x']), repr(m['cell_y']), repr(m['y_offset']), m['length'], m['skin'])")
  echo -n "$f $TAG: "; taskset -c 1 "$DIR/harness_$TAG" "$DIR/$f" 200 $M $TAG
done
