#!/usr/bin/env bash
# One GPU call for the force launches that integrate their rows (device.fuses_integration; run from
# the project root after `source .gpu/env`): the GPU checks (K partitions bitwise one device, the
# split passes included), fused against apart on the dense bed (fused.py), the bed's throughput
# against Warp's example in the same process, and where the history step's time goes. Logs and
# JSON go to $OUT.
set -u
OUT="${OUT:-bench/results}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
TAG="${TAG:-$(nvidia-smi --query-gpu=name --format=csv,noheader | grep -o 'H[12]00' | head -1 | tr H h)}"
LOG="$OUT_ABS/gpu_fused_$TAG.log"
T0=$SECONDS
run() {  # limit, title, script and arguments (from bench/)
  local limit=$1 title=$2
  shift 2
  echo "== $title at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "$limit" python3 "$@" --device cuda:0 --out "$OUT_ABS") 2>&1 | grep -v '^Module ' | tail -40
}
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  run "${LIMIT_FUSED:-200}" "fused against apart" fused.py --tag "$TAG"
  run "${LIMIT_CHECKS:-200}" "gpu checks" gpu_checks.py --tag "$TAG"
  run "${LIMIT_BED:-150}" "throughput bed" throughput.py --scenes bed --sizes 1000000,4000000 --neighbor skin_full \
    --budget 120 --tag "${TAG}_fused"
  run "${LIMIT_PROFILE:-90}" "step profile" step_profile.py --cases history_full --tag "${TAG}_fused"
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
grep -v "^\[" "$LOG" | tail -120
