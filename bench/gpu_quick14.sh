#!/usr/bin/env bash
# One short GPU call for issue 14's open rows (run from the project root after `source .gpu/env`):
# the dense settled bed with contact candidates at 1M and 4M against Warp's example in the same
# process (throughput.py --scenes bed --neighbor skin), the ring checks (gpu_checks.py
# --ring-only), and the exchange in step time with the list's rows (exchange.py). Each part has a
# hard limit, most important first; JSON goes to $OUT, logs to one file ($OUT/gpu_quick14.log).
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
  echo "== throughput bed, contact candidates (tag $TAG)"
  (cd bench && timeout -k 5 "${LIMIT_BED:-230}" python3 throughput.py --scenes bed --sizes 1000000,4000000 \
    --device cuda:0 --neighbor skin --skin 0.1 --out "$OUT_ABS" --budget 190 --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -14
  echo "== ring checks at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_RING:-100}" python3 gpu_checks.py --ring-only --device cuda:0 --out "$OUT_ABS" \
    --tag "${TAG}_ring") 2>&1 | grep -v '^Module ' | tail -4
  echo "== exchange at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "${LIMIT_EXCHANGE:-160}" python3 exchange.py --device cuda:0 --out "$OUT_ABS" --budget 120 \
    --tag "$TAG") 2>&1 | grep -v '^Module ' | tail -16
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
tail -50 "$LOG"
