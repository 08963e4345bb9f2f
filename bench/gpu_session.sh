#!/usr/bin/env bash
# One GPU call for the correctness checks, the exchange in step time and the README's GPU quick
# start (run from the project root after `source .gpu/env`). At most 8 files come back from a
# call, so everything but the JSON goes into one log: $OUT/gpu_session.log.
set -u
OUT="${OUT:-bench/results}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
LOG="$OUT_ABS/gpu_session.log"
T0=$SECONDS
{
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  echo "== quick start: python3 -m dem_warp run scenes/settle.toml (devices.kind auto)"
  timeout -k 5 120 python3 -m dem_warp run scenes/settle.toml --out /tmp/settle_gpu --overwrite 2>&1 | grep -v '^Module '
  echo "== tests/test_devices_auto.py on the GPU machine"
  timeout -k 5 120 python3 -m pytest -q -p no:cacheprovider tests/test_devices_auto.py 2>&1 | tail -5
  echo "== gpu_checks"
  (cd bench && timeout -k 5 150 python3 gpu_checks.py --out "$OUT_ABS" --device cuda:0) 2>&1 | grep -v '^Module ' | tail -40
  echo "== exchange"
  (cd bench && timeout -k 5 200 python3 exchange.py --out "$OUT_ABS" --device cuda:0 --budget 150) 2>&1 | grep -v '^Module ' | tail -30
  echo "== done in $((SECONDS - T0))s"
} > "$LOG" 2>&1
rm -f "$OUT_ABS"/*.png
tail -60 "$LOG"
