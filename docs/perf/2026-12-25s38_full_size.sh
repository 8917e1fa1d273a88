#!/bin/bash
# session 38: full-size scenario 1 on packings 0-3, then the packing term added to session 35's
# full-size front fit (packings 1, 2) and full-size twin (truth on packing 1: packings 2, 3)
cd /work/main
/usr/bin/time -v .venv/bin/snowjax reproduce --out out/s38/repro_s1 --only scenario_1 --seeds 4 --no-progress > out/s38/repro_s1.log 2>&1
ls out/s38/repro_s1 >> out/s38/repro_s1.log
S1=out/s38/repro_s1/scenario_1_seed1.nc; S2=out/s38/repro_s1/scenario_1_seed2.nc; S3=out/s38/repro_s1/scenario_1_seed3.nc
cp out/front_fit_s35_restart.nc out/s38/front_full_packings.nc
/usr/bin/time -v .venv/bin/snowjax fit front --warm-from out/reproduce_s1/scenario_1.nc --spinup 10 --starts "0.1,10,0.5;0.3,3,0.4" --max-iter 8 --cpu-devices 2 --no-progress --restart --out out/s38/front_full_packings.nc --redo-curvature --packings 1,2 --packing-from $S1 --packing-from $S2 > out/s38/front_full_packings.log 2>&1
cp out/twin_fit_s35_restart.nc out/s38/twin_full_packings.nc
/usr/bin/time -v .venv/bin/snowjax fit out/twin_truth.nc --warm-from out/reproduce_s1/scenario_1.nc --spinup 30 --scan corners --scan-keep 2 --max-iter 8 --cpu-devices 2 --restart --no-progress --out out/s38/twin_full_packings.nc --redo-curvature --packings 2,3 --packing-from $S2 --packing-from $S3 > out/s38/twin_full_packings.log 2>&1
echo done > out/s38/full.done
