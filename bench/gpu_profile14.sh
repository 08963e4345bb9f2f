#!/usr/bin/env bash
# GPU calls for the every-step grid's split end steps and the step's time (run from the project
# root after `source .gpu/env`; two parts, each one call). PART=1: the force launches with the end
# steps inline, split and absent for the lists and the every-step grid (end_steps.py at 4M), and
# where a step's time goes (step_profile.py: device work against wall time). PART=2: the GPU
# checks (gpu_checks.py: K partitions bitwise one, the split passes included), what bounds the
# "ends" launch (ends_latency.py) and the bed's every-step grid rows against Warp's example in the
# same process (throughput.py). JSON to $OUT, log
# to $OUT/gpu_profile14_<part>.log.
set -u
OUT="${OUT:-bench/results}"
PART="${PART:-1}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
TAG="${TAG:-$(nvidia-smi --query-gpu=name --format=csv,noheader | grep -o 'H[12]00' | head -1 | tr H h)}"
LOG="$OUT_ABS/gpu_profile14_$PART.log"
T0=$SECONDS
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  if [ "$PART" = 1 ]; then
    echo "== end steps (tag $TAG)"
    (cd bench && timeout -k 5 "${LIMIT_END:-270}" python3 end_steps.py --device cuda:0 --out "$OUT_ABS" --tag "$TAG") \
      2>&1 | grep -v '^Module ' | grep -v '^{' | tail -10
    echo "== step profile at $((SECONDS - T0))s"
    (cd bench && timeout -k 5 "${LIMIT_PROFILE:-270}" python3 step_profile.py --device cuda:0 --out "$OUT_ABS" \
      --cases "${CASES:-frictionless_full,history_full,frictionless_every_step,history_every_step}" --tag "$TAG") \
      2>&1 | grep -v '^Module ' | tail -64
  else
    echo "== gpu checks (tag $TAG)"
    (cd bench && timeout -k 5 "${LIMIT_CHECKS:-200}" python3 gpu_checks.py --device cuda:0 --out "$OUT_ABS" --tag "$TAG") \
      2>&1 | grep -v '^Module ' | grep -v '^\[{' | tail -40
    echo "== ends latency at $((SECONDS - T0))s"
    (cd bench && timeout -k 5 "${LIMIT_ENDS:-90}" python3 ends_latency.py --device cuda:0 --out "$OUT_ABS" \
      --cases frictionless_full,history_full,frictionless_every_step --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -6
    echo "== throughput bed, ${NEIGHBOR:-every_step} at $((SECONDS - T0))s"
    (cd bench && timeout -k 5 "${LIMIT_BED:-200}" python3 throughput.py --scenes bed --sizes "${SIZES:-1000000,4000000}" \
      --device cuda:0 --neighbor "${NEIGHBOR:-every_step}" --out "$OUT_ABS" --budget 170 --tag "${TAG}_every_step") \
      2>&1 | grep -v '^Module ' | tail -16
  fi
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
tail -90 "$LOG"
