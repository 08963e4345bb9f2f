#!/usr/bin/env bash
# Dense settled bed on one GPU, for the GPU machine (run from the project root after
# `source .gpu/env`): dem_warp frictionless / friction / history (Hertz, rotation on with friction)
# and Warp's example kernels at their interaction range (and as shipped, 5 r) on the same bed, in
# the same process, at 1M and 4M spheres, each with the every-step grid and with contact
# candidates (neighbor.list = "skin"): throughput.py --scenes bed. The bed is dense_bed.py's
# settled 10k bed (bench/results/dense_bed_settled.npz) tiled side by side (5-6 contacts per
# particle, counted exactly in each row). JSON is rewritten after every row, so a call cut short
# keeps what it measured. Results go to $OUT (default bench/results); SIZES overrides the sizes;
# NEIGHBOR (every_step,skin) picks the ways of finding contacts, SKIN the list's skin (0.1 d).
set -u
OUT="${OUT:-bench/results}"
DEV="${DEVICE:-cuda:0}"
SIZES="${SIZES:-1000000,4000000}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
T0=$SECONDS
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv > "$OUT/nvidia_smi_dense.txt" 2>&1 || true
(cd bench && timeout -k 5 "${LIMIT:-540}" python3 throughput.py --scenes bed --sizes "$SIZES" --device "$DEV" \
  --neighbor "${NEIGHBOR:-every_step,skin}" --skin "${SKIN:-0.1}" \
  --out "$OUT_ABS" --budget "${BUDGET:-360}" ${TAG:+--tag "$TAG"} ${QUICK:+--quick}) > "$OUT/gpu_dense.log" 2>&1
rc=$?
grep -v '^Module ' "$OUT/gpu_dense.log" | tail -30
echo "== gpu_dense rc=$rc in $((SECONDS - T0))s"
ls -la "$OUT"
