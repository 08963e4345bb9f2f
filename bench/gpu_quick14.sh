#!/usr/bin/env bash
# One GPU call for issue 14's rows (run from the project root after `source .gpu/env`): the dense
# settled bed at 1M and 4M, with contact candidates and the every-step grid (NEIGHBOR), against
# Warp's example in the same process (throughput.py --scenes bed), the end steps' cost and split
# (end_steps.py at 4M), the GPU checks (gpu_checks.py;
# RING_ONLY=1 for the ring checks alone), the exchange in step time with the list's rows
# (exchange.py) and the accuracy cases on the GPU (accuracy.py). Each part has a hard limit, most
# important first; JSON goes to $OUT, logs to one file ($OUT/gpu_quick14.log).
set -u
OUT="${OUT:-bench/results}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
TAG="${TAG:-$(nvidia-smi --query-gpu=name --format=csv,noheader | grep -o 'H[12]00' | head -1 | tr H h)}"
LOG="$OUT_ABS/gpu_quick14.log"
T0=$SECONDS
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  echo "== throughput bed, ${NEIGHBOR:-every_step,skin,skin_full} (tag $TAG)"
  (cd bench && timeout -k 5 "${LIMIT_BED:-190}" python3 throughput.py --scenes bed --sizes "${SIZES:-1000000,4000000}" \
    --device cuda:0 --neighbor "${NEIGHBOR:-every_step,skin,skin_full}" --skin 0.1 --out "$OUT_ABS" --budget 160 --tag "$TAG") \
    2>&1 | grep -v '^Module ' | tail -22
  echo "== end steps at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_END:-100}" python3 end_steps.py --device cuda:0 --out "$OUT_ABS" --tag "$TAG") \
    2>&1 | grep -v '^Module ' | grep -v '^{' | tail -8
  echo "== gpu checks at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_CHECKS:-130}" python3 gpu_checks.py ${RING_ONLY:+--ring-only} --device cuda:0 \
    --out "$OUT_ABS" --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -30
  echo "== exchange at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_EXCHANGE:-110}" python3 exchange.py --device cuda:0 --out "$OUT_ABS" --budget 90 \
    --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -16
  echo "== accuracy at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_ACCURACY:-45}" python3 accuracy.py --device cuda:0 --out "$OUT_ABS" --budget 30 \
    --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -16
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
tail -50 "$LOG"
