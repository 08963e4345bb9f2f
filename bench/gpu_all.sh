#!/usr/bin/env bash
# All GPU benchmarks in one call, for the GPU machine (run from the project root after
# `source .gpu/env`): GPU correctness checks, throughput, exchange, scaling, accuracy, on cuda:0
# (stability is a property of the method, measured on the CPU).
# JSON + PNG + logs go to $OUT (default bench/results). Each script has a soft budget (it starts
# no new case after it) and a hard timeout, so the whole call ends in about 7.5 minutes.
set -u
OUT="${OUT:-bench/results}"
DEV="${DEVICE:-cuda:0}"
TAG="${TAG:-}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
T0=$SECONDS
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$OUT/nvidia_smi.txt" 2>&1 || true
python3 -c "import warp as wp; wp.init(); print(wp.__version__, wp.get_device('$DEV').name)" 2>&1 | tail -1

run() {
  local name=$1 limit=$2; shift 2
  local start=$SECONDS
  echo "== $name (hard limit ${limit}s, at ${start}s)"
  (cd bench && timeout -k 5 "$limit" python3 "$name.py" --out "$OUT_ABS" --device "$DEV" ${TAG:+--tag "$TAG"} ${QUICK:+--quick} "$@") \
    > "$OUT/$name.log" 2>&1
  local rc=$?
  grep -v '^Module ' "$OUT/$name.log" | tail -45
  echo "== $name rc=$rc in $((SECONDS - start))s"
}
OUT_ABS="$(cd "$OUT" && pwd)"

run gpu_checks  60
run throughput 170 --budget 120 --scenes lattice  # the dense bed: gpu_dense.sh
run exchange   120 --budget 80
run scaling     80 --budget 50
run accuracy    50 --budget 30
echo "== all done in $((SECONDS - T0))s"
ls -la "$OUT"
