#!/bin/bash
# Session 40: the gradient horizon of mu_g at scenarios 1, 3 and 7 rerun on today's engine
# (RESULTS.md's table is from 2026-12-18). Usage: bash docs/perf/2026-12-25s40_gradient_horizon.sh
cd /work/main; export JAX_PLATFORMS=cpu
for s in 1 3 7; do
  echo "# scenario $s, $(date -u +%T)"
  PYTHONPATH=/tmp/w1 .venv/bin/python -P benchmarks/gradient_horizon.py --scenario $s --parameter mu_g \
    --rules exact,smooth_w0.2,smooth_w0.05 2>&1 | grep -v "^E1224\|cpu_aot"
done
echo "# done $(date -u +%T)"
# and the eta rows (no derivative under the exact rule)
for s in 3 7; do for p in eta_a eta_f; do
  echo "# scenario $s, $p, $(date -u +%T)"
  PYTHONPATH=/tmp/w1 .venv/bin/python -P benchmarks/gradient_horizon.py --scenario $s --parameter $p \
    --rules smooth_w0.2,smooth_w0.05 2>&1 | grep -v "^E1224\|cpu_aot"
done; done
echo "# done $(date -u +%T)"
