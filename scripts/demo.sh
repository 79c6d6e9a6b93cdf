#!/usr/bin/env bash
# The main job: simulate a scene -> train its encoder on the reference trial -> associate the changed
# trial offline (success table) -> replay the changed trial through the live nodes and print the final
# associations as a /byenc/associations subscriber sees them.
# Usage: scripts/demo.sh [OUT_DIR (runs/demo)] [SEED (2026)]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
OUT=${1:-runs/demo}
SEED=${2:-2026}
PY=.venv/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$((20 + RANDOM % 60))}
started=$(date +%s)

echo "== simulate (seed $SEED) -> $OUT/scene"
[ -f "$OUT/scene/gt.json" ] || $PY -m byenc_ros.cli.simulate --out "$OUT/scene" --seed "$SEED" --frames 150
echo "== trainer (PointNet, config/train_default.yaml) -> $OUT/model"
[ -f "$OUT/model/bank.npz" ] || $PY -m byenc_ros.cli.trainer --bag "$OUT/scene/reference" --out "$OUT/model" --no-progress
echo "== evaluate (offline) -> $OUT/eval"
$PY -m byenc_ros.cli.evaluate --model "$OUT/model" --bag "$OUT/scene/new" --gt "$OUT/scene/gt.json" \
  --output "$OUT/eval/associations.json" --chart "$OUT/eval/success.png"

echo "== live: pipeline node + play the new trial at 1x + listen on /byenc/associations"
$PY -m byenc_ros.nodes.pipeline --ros-args --params-file config/byenc.yaml -p model_dir:="$OUT/model" \
  > "$OUT/pipeline.log" 2>&1 &
pipeline=$!
trap 'kill -INT $pipeline 2>/dev/null || true' EXIT
$PY -m byenc_ros.cli.listen --quiet --output "$OUT/live_associations.json" --timeout 300 &
listener=$!
$PY -m byenc_ros.cli.play --bag "$OUT/scene/new" --wait-subscribers 60 > "$OUT/play.log" 2>&1
wait $listener
kill -INT $pipeline && wait $pipeline || true
echo "== done in $(( $(date +%s) - started )) s; outputs in $OUT"
