#!/usr/bin/env bash
# Everything wbp owes the GPU, in one device call (after .gpu/1 stash and .gpu/2 unpack, see the brief):
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh
# Installs the checkout into /tmp/site (no index), runs the kernel/solver tests on cuda:0, the demo with the
# paper's settings and the benchmarks, and leaves logs and JSON under $OUT.
set -uo pipefail
OUT="${OUT:-/tmp/wbp-out}"; mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . || exit 1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
WBP_TEST_DEVICES=cuda:0 python3 -P -m pytest -q -p no:cacheprovider tests/test_render.py tests/test_unary.py \
  tests/test_pairwise.py tests/test_messages.py tests/test_resample.py tests/test_augment.py tests/test_solver.py \
  2>&1 | tee "$OUT/pytest_cuda.log" | tail -15
python3 -P -m wbp.apps.cli demo --device cuda:0 --profile --no-trace --json "$OUT/demo.json" 2>&1 | tee "$OUT/demo.log"
python3 -P benchmarks/bench_unary.py --device cuda:0 2>&1 | tail -12
python3 -P benchmarks/bench_messages.py --devices cuda:0 2>&1 | tail -12
python3 -P benchmarks/bench_render.py --devices cuda:0 2>&1 | tail -6
python3 -P benchmarks/bench_iteration.py --device cuda:0 2>&1 | tail -30
cp benchmarks/results/*.json benchmarks/results/*.png "$OUT"/ 2>/dev/null
ls -la "$OUT"
