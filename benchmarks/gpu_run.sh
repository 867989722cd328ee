#!/usr/bin/env bash
# wbp's GPU work, in device calls of at most 10 minutes (after the .gpu/1 stash and .gpu/2 unpack of the brief):
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh bench      # iteration times, demo (~7 min)
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh core       # tests on cuda:0, kernel benchmarks
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh eval-seg   # full eval + seg training, together
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh eval       # the scenes eval-seg did not finish
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh eval-learned   # the tables on learned heatmaps
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh ablation       # paper, x30 vs default, 3 seeds
#   export PYTHONPATH=/tmp/site && bash benchmarks/gpu_run.sh particles      # MP+RGB-D at N = 1000, 3000
# Installs the checkout into /tmp/site (no index) and packs logs and results into $OUT/<stage>.tgz (a device
# call returns at most 8 files); the seg weights come back beside it. Unpack here with
#   tar xzf /work/.device/.../core.tgz -C benchmarks/results/gpu
# A rehearsal on a CPU machine, in a scratch clone (the benchmarks write into benchmarks/results/) with wbp
# installed, checks every command line before a device call spends GPU time on it:
#   DRY=15 WBP_GPU_DEV=cpu WBP_TORCH_DEV=cpu OUT=/tmp/dry bash benchmarks/gpu_run.sh <stage>
# (no install; every command stops after 15 s; look for "error" in the logs).
set -uo pipefail
stage="${1:-core}"
OUT="${OUT:-/tmp/wbp-out}"; mkdir -p "$OUT"
res="/tmp/wbp-res/$stage"; rm -rf "$res"; mkdir -p "$res"
export PYTHONUNBUFFERED=1
DEV="${WBP_GPU_DEV:-cuda:0}"   # Warp device
TDEV="${WBP_TORCH_DEV:-cuda}"  # PyTorch device of the segmentation network
DEVS="$DEV,$DEV,$DEV,$DEV"     # eval workers
t() { local s="$1"; shift; timeout "${DRY:-$s}" "$@"; }  # timeout, shortened for a rehearsal
if [ -z "${DRY:-}" ]; then
  python3 -m pip install -q --no-deps --no-build-isolation --no-index --upgrade --target /tmp/site . || exit 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$res/gpu.txt"
# The full eval within $1 seconds. Its folder outlives the stage and --resume keeps its finished scenes, so
# when the time does not suffice the stage "eval" on the same warm machine runs the scenes left.
full_eval() {
  mkdir -p /tmp/wbp-eval/full "$res/eval"
  t "$1" python3 -P -m wbp.apps.cli eval --out /tmp/wbp-eval/full --resume \
    --devices $DEVS --cache /tmp/wbp-cache 2>&1 | tee -a /tmp/wbp-eval/full/eval.log | tail -30
  cp -r /tmp/wbp-eval/full/. "$res/eval/"
}
pack() { tar czf "$OUT/$stage.tgz" --exclude="*.pt" -C "$res" . && ls -la "$OUT"; }
trap pack EXIT

case "$stage" in
bench)
  # The headline numbers first, in a call of their own: a machine taken back mid-call returns nothing. A run
  # cut short leaves the N it finished in iteration.partial.json.
  t 380 python3 -P benchmarks/bench_iteration.py --device $DEV --budget 40 --merge --no-plot 2>&1 \
    | tee "$res/bench_iteration.log" | tail -40
  t 60 python3 -P -m wbp.apps.cli demo --device $DEV --profile --no-trace --json "$res/demo.json" 2>&1 \
    | tee "$res/demo.log"
  cp benchmarks/results/iteration*.json "$res"/
  ;;
core)
  t 200 env WBP_TEST_DEVICES=$DEV python3 -P -m pytest -q -p no:cacheprovider tests/test_render.py \
    tests/test_unary.py tests/test_pairwise.py tests/test_messages.py tests/test_resample.py tests/test_augment.py \
    tests/test_solver.py tests/test_object_flip.py 2>&1 | tee "$res/pytest_cuda.log" | tail -25
  t 35 python3 -P benchmarks/bench_unary.py --device $DEV 2>&1 | tee "$res/bench_unary.log" | tail -12
  t 35 python3 -P benchmarks/bench_messages.py --devices $DEV 2>&1 | tee "$res/bench_messages.log" | tail -12
  t 25 python3 -P benchmarks/bench_render.py --devices $DEV 2>&1 | tee "$res/bench_render.log" | tail -6
  # the defaults (jitter 8, three rounds, roll turns): every turn jittered or the four best, a coarse look or not
  t 45 python3 -P benchmarks/bench_object_flip.py --device $DEV --jitter 8 --refine 3 --roll 0.5 2>&1 \
    | tee "$res/bench_object_flip.log" | tail -8
  cp benchmarks/results/*.json "$res"/
  ;;
eval-seg)
  mkdir -p "$res/eval" "$res/seg"
  # Training and evaluation share the GPU; the eval's timings are not what it measures.
  ( t 560 python3 -P -m wbp.apps.cli train-seg --device $TDEV --synth-device $DEV --workers 8 --scenes 5000 \
      --epochs 30 --width-mult 0.5 --batch 16 --max-minutes "${SEG_MINUTES:-7.5}" --out "$res/seg/seg_weights.pt" \
      >"$res/seg/train.log" 2>&1; cp "$res/seg/seg_weights.pt" "$OUT/" 2>/dev/null ) &
  full_eval "${EVAL_SECONDS:-520}"
  wait
  tail -5 "$res/seg/train.log"
  ;;
eval)
  # The full eval alone, resumed from what an earlier eval-seg or eval call on this machine finished.
  full_eval "${EVAL_SECONDS:-560}"
  ;;
eval-learned)
  # Tables I and II on the network's heatmaps (weights from eval-seg, carried back in as SEG_WEIGHTS).
  mkdir -p "$res/eval_learned" /tmp/wbp-eval/learned
  t "${EVAL_SECONDS:-540}" python3 -P -m wbp.apps.cli eval --out /tmp/wbp-eval/learned --resume \
    --devices $DEVS --cache /tmp/wbp-cache --heatmaps learned \
    --seg-weights "${SEG_WEIGHTS:-wbp/assets/seg_weights.pt}" 2>&1 | tee -a /tmp/wbp-eval/learned/eval.log | tail -30
  cp -r /tmp/wbp-eval/learned/. "$res/eval_learned/"
  python3 -P benchmarks/bench_seg.py --weights "${SEG_WEIGHTS:-wbp/assets/seg_weights.pt}" --device $TDEV \
    --synth-device $DEV --workers 8 --scenes 200 --out "$res/seg_iou" 2>&1 | tail -5
  ;;
ablation)
  # MP+RGB-D on the full benchmark, three solver seeds: the paper's method (uniform init, the paper's unary,
  # no flips), the default without the axis proposals, the default with the initial draw oversampled x30
  # (session 15: the class target at both CPU seeds), and the default (benchmarks/ACCURACY.md: CPU figures).
  # ABLATION_SEEDS="0" / "1" / "2" splits the twelve runs over device calls (10 minutes each at most).
  paper="occlusion_margin=0 object_flip_every=0 init_axis_frac=0 init_oversample=1 flip_prob=0 depth_sigma=0.01"
  for seed in ${ABLATION_SEEDS:-0 1 2}; do
    for v in "paper:$paper" "noaxis:init_axis_frac=0" "os30:init_oversample=30" "default:init_axis_frac=0.8"; do
      name="${v%%:*}"; cfgs=""; for c in ${v#*:}; do cfgs="$cfgs --config $c"; done
      t 170 python3 -P -m wbp.apps.cli eval --out "$res/ablation_${name}_s$seed" --methods MP+RGB-D \
        --device $DEV --cache /tmp/wbp-cache --seed "$seed" --quiet $cfgs 2>&1 | tail -3
    done
  done
  ;;
particles)
  # MP+RGB-D on the full benchmark with more particles per part (ACCURACY.md: N = 1000 on the scenes of the
  # failures, CPU). --resume: a call cut short is taken up by the next on the same warm machine.
  for n in ${PARTICLES:-1000 3000}; do
    mkdir -p "/tmp/wbp-eval/n$n" "$res/eval_n$n"
    t "${EVAL_SECONDS:-270}" python3 -P -m wbp.apps.cli eval --out "/tmp/wbp-eval/n$n" --resume \
      --methods MP+RGB-D --particles "$n" --devices $DEVS --cache /tmp/wbp-cache --quiet 2>&1 | tail -3
    cp -r "/tmp/wbp-eval/n$n/." "$res/eval_n$n/"
  done
  ;;
*)
  echo "unknown stage $stage (bench | core | eval-seg | eval | eval-learned | ablation | particles)" >&2; exit 2
  ;;
esac
