#!/bin/bash
# Session 40: the gradient horizons against a converged difference (benchmarks/gradient_horizon.py
# with its default --fd-steps ladder, 1e-5 .. 1e-9; the tree at /tmp/w2). Usage: bash docs/perf/2026-12-25s40_gradient_horizon_ladder.sh
cd /work/main; export JAX_PLATFORMS=cpu
for s in 1 3 7; do
  echo "# scenario $s, mu_g, $(date -u +%T)"
  PYTHONPATH=/tmp/w2 .venv/bin/python -P /tmp/w2/benchmarks/gradient_horizon.py --scenario $s --parameter mu_g \
    --rules exact,smooth_w0.2,smooth_w0.05 2>&1 | grep -v "^E1224\|cpu_aot"
done
for s in 3 7; do for p in eta_a eta_f; do
  echo "# scenario $s, $p, $(date -u +%T)"
  PYTHONPATH=/tmp/w2 .venv/bin/python -P /tmp/w2/benchmarks/gradient_horizon.py --scenario $s --parameter $p \
    --rules smooth_w0.2,smooth_w0.05 2>&1 | grep -v "^E1224\|cpu_aot"
done; done
echo "# done $(date -u +%T)"
