#!/bin/bash
# the README's first command without the install: cold (empty caches), then warm
cd /work/main
D=out/s38/main; mkdir -p $D
export SNOWJAX_CACHE_DIR=$(mktemp -d /tmp/snowjax_cold.XXXX)
/usr/bin/time -v .venv/bin/snowjax fit front --quick --no-progress --out $D/fit_front_quick.nc > $D/front_cold.log 2>&1
/usr/bin/time -v .venv/bin/snowjax fit tail --quick --no-progress --out $D/fit_tail_quick.nc > $D/tail_cold.log 2>&1
/usr/bin/time -v .venv/bin/snowjax fit front --quick --no-progress --out $D/fit_front_quick_b.nc > $D/front_warm.log 2>&1
/usr/bin/time -v .venv/bin/snowjax fit tail --quick --no-progress --out $D/fit_tail_quick_b.nc > $D/tail_warm.log 2>&1
echo done > out/s38/main.done
