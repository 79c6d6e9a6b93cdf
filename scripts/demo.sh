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

echo "== live: mapper, encoder, association nodes + play the new trial at 1x + listen on /byenc/associations"
# Separate processes, as `ros2 run byenc_ros <node>` starts them: the one-process `pipeline` falls
# behind 1x on this scene (see README, Live nodes).
nodes=()
for node in encoder_node association_node mapper_node; do
  $PY -m byenc_ros.nodes.$node --ros-args --params-file config/byenc.yaml -p model_dir:="$OUT/model" \
    > "$OUT/$node.log" 2>&1 &
  nodes+=($!)
done
trap 'kill -INT "${nodes[@]}" 2>/dev/null || true' EXIT
for ready in "encoder_node.log:-> /byenc/votes" "association_node.log:-> /byenc/associations"; do
  for _ in $(seq 600); do grep -q -- "${ready#*:}" "$OUT/${ready%%:*}" && break; sleep 0.1; done
done
sleep 3  # DDS discovery between the nodes: observations published before it completes are lost
$PY -m byenc_ros.cli.listen --quiet --output "$OUT/live_associations.json" --timeout 300 &
listener=$!
$PY -m byenc_ros.cli.play --bag "$OUT/scene/new" --wait-subscribers 60 > "$OUT/play.log" 2>&1
wait $listener
kill -INT "${nodes[@]}" && wait "${nodes[@]}" || true
echo "== done in $(( $(date +%s) - started )) s; outputs in $OUT"
