#!/usr/bin/env bash
# One GPU call (from the project root after `source .gpu/env`): the end steps' cost and their split
# into their own launch on the 4M dense bed (end_steps.py), the bed's throughput rows with contact
# candidates (throughput.py, half and full list), and the GPU checks (gpu_checks.py: K partitions
# bitwise one, which runs the split passes). JSON to $OUT, log to $OUT/gpu_end_steps.log.
set -u
OUT="${OUT:-bench/results}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
TAG="${TAG:-$(nvidia-smi --query-gpu=name --format=csv,noheader | grep -o 'H[12]00' | head -1 | tr H h)}"
LOG="$OUT_ABS/gpu_end_steps.log"
T0=$SECONDS
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  echo "== end steps (tag $TAG)"
  (cd bench && timeout -k 5 "${LIMIT_END:-150}" python3 end_steps.py --device cuda:0 --n "${N:-4000000}" \
    --out "$OUT_ABS" --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -8
  echo "== throughput bed at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_BED:-200}" python3 throughput.py --scenes bed --sizes "${SIZES:-1000000,4000000}" \
    --device cuda:0 --neighbor "${NEIGHBOR:-skin,skin_full}" --skin 0.1 --out "$OUT_ABS" --budget 160 --tag "$TAG") \
    2>&1 | grep -v '^Module ' | tail -18
  echo "== gpu checks at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_CHECKS:-150}" python3 gpu_checks.py --device cuda:0 --out "$OUT_ABS" --tag "$TAG") \
    2>&1 | grep -v '^Module ' | grep -v '^\[{' | tail -40
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
tail -60 "$LOG"
