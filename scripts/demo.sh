#!/usr/bin/env bash
# The main job: simulate a scene -> train its encoder on the reference trial -> associate the changed trial
# offline (success table) -> replay the changed trial through the live nodes and print the final
# associations as a byenc/associations subscriber sees them.
# Usage: scripts/demo.sh [OUT_DIR (runs/demo)] [SEED (2026)]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh
OUT=${1:-runs/demo}
SEED=${2:-2026}
PY=.venv/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$((20 + RANDOM % 60))}
started=$(date +%s)
mkdir -p "$OUT/eval"

echo "== 1/4 simulate (seed $SEED): two trials of 150 frames, 2 objects added and 2 removed between them, 1 hidden under a cover in each -> $OUT/scene"
[ -f "$OUT/scene/gt.json" ] || $PY -m byenc_ros.cli.simulate --out "$OUT/scene" --seed "$SEED" --frames 150
echo "== 2/4 trainer (PointNet, config/train_default.yaml) -> $OUT/model"
[ -f "$OUT/model/bank.npz" ] || $PY -m byenc_ros.cli.trainer --bag "$OUT/scene/reference" --out "$OUT/model"
echo "== 3/4 evaluate (offline) -> $OUT/eval"
$PY -m byenc_ros.cli.evaluate --model "$OUT/model" --bag "$OUT/scene/new" --gt "$OUT/scene/gt.json" \
  --output "$OUT/eval/associations.json" --chart "$OUT/eval/success.png" --map-png "$OUT/eval/changes.png" \
  | tee "$OUT/eval/evaluate.txt"

echo "== 4/4 live: mapper, encoder, association nodes + play the new trial at 1x + listen on byenc/associations"
# Separate processes, as `ros2 run byenc_ros <node>` starts them (`pipeline` starts the same three processes;
# started one by one here for a log file per node).
nodes=()
for node in encoder_node association_node mapper_node; do
  $PY -m byenc_ros.nodes.$node --ros-args --params-file config/byenc.yaml -p model_dir:="$OUT/model" \
    > "$OUT/$node.log" 2>&1 &
  nodes+=($!)
done
trap 'kill -INT "${nodes[@]}" 2>/dev/null || true' EXIT
$PY -m byenc_ros.cli.listen --quiet --output "$OUT/live_associations.json" --timeout 300 > "$OUT/listen.txt" &
listener=$!
# play starts once the mapper subscribes to the camera topics and the encoder, association and listener to
# theirs (the ROS graph, not log lines), so no frame is published before the pipeline is up
$PY -m byenc_ros.cli.play --bag "$OUT/scene/new" --wait-subscribers 120 \
  --downstream byenc/observations byenc/votes byenc/associations 2> >(tee "$OUT/play.log" >&2)
echo "   replay done; the association node publishes the final assignment after 5 s without votes"
wait $listener
kill -INT "${nodes[@]}" && wait "${nodes[@]}" || true
trap - EXIT

echo
echo "== live final assignment (a byenc/associations subscriber's view, $OUT/live_associations.json)"
cat "$OUT/listen.txt"
echo
echo "== offline success rates and open-world scores against gt ($OUT/eval/evaluate.txt)"
sed -n '/^ \{10,\}/,$p' "$OUT/eval/evaluate.txt" | grep -v '^wrote'
echo
echo "== pictures"
echo "   reference instance map (top down): $OUT/model/map/instance_map.png"
echo "   training loss curve:               $OUT/model/loss_curve.png"
echo "   success per method and hard case:  $OUT/eval/success.png"
echo "   what changed (top down, both trials): $OUT/eval/changes.png (moved: arrows, added: blue, removed: x)"
echo
echo "== the live topics (ROS_DOMAIN_ID=$ROS_DOMAIN_ID)"
echo "   start the nodes as in step 4 (or: ros2 launch byenc_ros byenc.launch.xml model_dir:=$OUT/model),"
echo "   then replay: $PY -m byenc_ros.cli.play --bag $OUT/scene/new"
echo "   byenc/associations   JSON tallies + final assignment:  $PY -m byenc_ros.cli.listen"
echo "   byenc/instances      fused instance clouds (PointCloud2, frame map): RViz PointCloud2 display, RGB8"
echo "   byenc/association_markers  labels and lines to the old places: RViz MarkerArray (transient local)"
echo "== done in $(( $(date +%s) - started )) s; outputs in $OUT"
