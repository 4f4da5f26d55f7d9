#!/usr/bin/env bash
# One-command GPU check of uni6d_tv on one CUDA GPU, in a set number of minutes:
#   1. times Uni6D and stock torchvision Mask R-CNN at 480x640 on the same card, in fp32, with
#      AMP, with channels_last and with both, against the paper's 39 ms a frame
#      (benchmarks/bench_inference.py; about a minute);
#   2. in the time left: renders synthetic YCB-Video scenes (../shared/data/ycbv/models when
#      present, else the built-in objects), trains Uni6D (ResNet-50-FPN, AMP) on them and
#      reports the ADD-S AUC on held-out scenes (benchmarks/gpu_check.py).
#
#   bash benchmarks/gpu_check.sh [--minutes N] [OUT_DIR]            # on a GPU machine; N default 10
#   bash benchmarks/gpu_check.sh --dry-run [--minutes N] [OUT_DIR]  # CPU toy run that checks the script itself
#
# Everything it prints is also kept in OUT_DIR (inference_*.txt, train.txt, results.json).
# Environment: PYTHON (default .venv/bin/python if present, else python3).
set -euo pipefail

cd "$(dirname "$0")/.."
DRY_RUN=0
MINUTES=10
while [[ $# -gt 0 ]]; do
  case "$1" in
    --dry-run) DRY_RUN=1; shift ;;
    --minutes)
      [[ $# -ge 2 && "$2" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "gpu_check.sh: --minutes needs a number of minutes, e.g. --minutes 5" >&2; exit 2; }
      MINUTES="$2"; shift 2 ;;
    -*) echo "gpu_check.sh: unknown option $1 (expected --dry-run, --minutes N, then OUT_DIR)" >&2; exit 2 ;;
    *) break ;;
  esac
done
OUT="${1:-${TMPDIR:-/tmp}/uni6d_gpu_check}"
mkdir -p "$OUT"
if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
MODELS=../shared/data/ycbv/models
MODELS_ARG=()
if [[ -d "$MODELS" ]]; then MODELS_ARG=(--models "$MODELS"); fi
START=$(date +%s)
DEADLINE=$(awk -v s="$START" -v m="$MINUTES" 'BEGIN { printf "%d", s + 60 * m }')
echo "uni6d_tv GPU check: $(date -u '+%Y-%m-%d %H:%M:%S UTC'), commit $(git rev-parse --short HEAD 2>/dev/null || echo unknown), $MINUTES minutes, out $OUT"
if [[ $DRY_RUN == 0 ]]; then
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
  "$PYTHON" - <<'PY'
import sys, torch
if not torch.cuda.is_available():
    sys.exit("gpu_check.sh: torch sees no CUDA device (use --dry-run to test the script on a CPU)")
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.get_device_name(0)}")
PY
fi

echo "== 1/2 inference time at 480x640, Uni6D against stock Mask R-CNN on the same card (paper: 39 ms a frame) =="
if [[ $DRY_RUN == 1 ]]; then
  TIMING=(--size 64x48 --arch resnet18 --repeats 1 --warmup 0 --detections 5 --threads 1)
else
  TIMING=(--device cuda --repeats 20 --warmup 5)
fi
for VARIANT in fp32 amp channels_last amp+channels_last; do
  FLAGS=()
  [[ $VARIANT == *amp* ]] && FLAGS+=(--amp)
  [[ $VARIANT == *channels_last* ]] && FLAGS+=(--channels-last)
  echo "-- $VARIANT"
  "$PYTHON" benchmarks/bench_inference.py "${TIMING[@]}" "${FLAGS[@]}" | tee "$OUT/inference_$VARIANT.txt"
done

BUDGET=$(( DEADLINE - $(date +%s) - 15 ))  # 15 s for the summary and the interpreter's exit
echo "== 2/2 synthetic data, training and ADD-S in the $BUDGET s left =="
if [[ $DRY_RUN == 1 ]]; then
  "$PYTHON" benchmarks/gpu_check.py --out "$OUT" "${MODELS_ARG[@]}" --budget-seconds "$BUDGET" --dry-run | tee "$OUT/train.txt"
else
  "$PYTHON" benchmarks/gpu_check.py --out "$OUT" "${MODELS_ARG[@]}" --budget-seconds "$BUDGET" | tee "$OUT/train.txt"
fi

echo "== summary =="
for VARIANT in fp32 amp channels_last amp+channels_last; do
  echo "$VARIANT: $(grep -h -E '^(paper|ratio Uni6D)' "$OUT/inference_$VARIANT.txt" | tr '\n' ' ')"
done
grep -h -E '^ADD-S AUC' "$OUT/train.txt" || true
echo "gpu_check.sh: done in $(( $(date +%s) - START )) s of $MINUTES minutes; results in $OUT"
