#!/usr/bin/env bash
# One GPU call for the full list's partner reads (contact.GATHERS; run from the project root after
# `source .gpu/env`): the GPU checks with the new default (bitwise K partitions == one device), the
# dense bed's throughput against Warp's example in the same process, a register cap sweep with the
# eager reads, and how far the reads' variants part after a few steps. Logs and JSON go to $OUT.
set -u
OUT="${OUT:-bench/results}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
TAG="${TAG:-$(nvidia-smi --query-gpu=name --format=csv,noheader | grep -o 'H[12]00' | head -1 | tr H h)}"
LOG="$OUT_ABS/gpu_gathers_$TAG.log"
T0=$SECONDS
run() {  # limit, title, script and arguments (from bench/)
  local limit=$1 title=$2
  shift 2
  echo "== $title at $((SECONDS - T0))s"
  (cd bench && timeout -k 5 "$limit" python3 "$@" --device cuda:0 --out "$OUT_ABS") 2>&1 | grep -v '^Module ' | tail -40
}
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  run "${LIMIT_CHECKS:-140}" "gpu checks" gpu_checks.py --tag "$TAG"
  run "${LIMIT_BED:-170}" "throughput bed" throughput.py --scenes bed --sizes 1000000,4000000 --neighbor skin_full \
    --budget 140 --tag "${TAG}_gathers"
  run "${LIMIT_CAPS:-110}" "history caps with eager reads" registers.py --caps 0,96,80 --gathers lazy,eager \
    --cases history_full --tag "${TAG}_gathers_caps"
  run "${LIMIT_PART:-70}" "how far the reads part after 21 steps" registers.py --caps 0 --gathers lazy,eager,ahead \
    --cases history_full,frictionless_full --steps 1 --repeats 1 --tag "${TAG}_gathers_part"
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
grep -v "^\[" "$LOG" | tail -120
