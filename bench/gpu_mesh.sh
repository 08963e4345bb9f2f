#!/usr/bin/env bash
# Mesh walls on one GPU, for the GPU machine (run from the project root after `source .gpu/env`;
# needs trimesh): mesh_gpu_checks.py (test_mesh.py's box, partition and restart checks on the
# GPU), mesh_walls.py (a mesh drum and a triangulated box against the box of planes,
# same spheres, same process) at 64k and 1M spheres, then silo_beverloo.py (the refilled mesh
# silo's flow against Beverloo at D/d = 6, 8, 10). Each has a soft budget and a hard limit; JSON
# is rewritten after every row. Results go to $OUT (default bench/results).
set -u
OUT="${OUT:-bench/results}"
DEV="${DEVICE:-cuda:0}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
OUT_ABS="$(cd "$OUT" && pwd)"
T0=$SECONDS
(cd bench && timeout -k 5 120 python3 mesh_gpu_checks.py --device "$DEV" --out "$OUT_ABS" ${TAG:+--tag "$TAG"}) \
  > "$OUT/gpu_mesh_checks.log" 2>&1
echo "== mesh_gpu_checks rc=$? in $((SECONDS - T0))s"; grep -v '^Module ' "$OUT/gpu_mesh_checks.log" | tail -10
(cd bench && timeout -k 5 "${LIMIT_WALLS:-200}" python3 mesh_walls.py --sizes 64000 1000000 --device "$DEV" \
  --out "$OUT_ABS" --budget 150 ${TAG:+--tag "$TAG"}) > "$OUT/gpu_mesh_walls.log" 2>&1
echo "== mesh_walls rc=$? in $((SECONDS - T0))s"; grep -v '^Module ' "$OUT/gpu_mesh_walls.log" | tail -12
(cd bench && timeout -k 5 "${LIMIT_SILO:-360}" python3 silo_beverloo.py --device "$DEV" \
  --out "$OUT_ABS" --budget 300 ${TAG:+--tag "$TAG"}) > "$OUT/gpu_silo.log" 2>&1
echo "== silo_beverloo rc=$? in $((SECONDS - T0))s"; grep -v '^Module ' "$OUT/gpu_silo.log" | tail -8
ls -la "$OUT"
