#!/usr/bin/env bash
# The CPU demo: a synthetic town, a mapping drive and a later query drive (1.5 m to the
# side, evening light, parked cars changed), preprocess, train on the mapping drive,
# embed, localise the query drive's camera images in the mapping drive's LiDAR map
# (2D->3D) and the reverse (3D->2D), print the recall table with chance beside it.
# Called by `make demo`; every setting is a variable that can be overridden.
set -euo pipefail

BIN=${BIN:-target/release}
WORK=${WORK:-work}
D=$WORK/demo
FRAMES=${FRAMES:-900}
TOWN=${TOWN:-7}
ROUTE=${ROUTE:-3}
STYLE=${STYLE:-downtown}
BLOCKS=${BLOCKS:-5}
MODEL=${MODEL:-vit_demo}
EPOCHS=${EPOCHS:-12}
BATCH=${BATCH:-32}
CAMERA_INPUT=${CAMERA_INPUT:-64x160}
LIDAR_INPUT=${LIDAR_INPUT:-32x160}
LR=${LR:-1e-3}
TRAIN_EXTRA=${TRAIN_EXTRA:-}

mkdir -p "$D"
start=$(date +%s)
# The KITTI-360 layout: poses in one world frame shared by both drives (KITTI odometry
# poses start at the origin of each sequence, which would not compare across drives).
if [ ! -f "$D/synth/data_poses/2013_05_28_drive_0001_sync/poses.txt" ]; then
  rm -rf "$D/synth"
  "$BIN/liploc-synth" --out "$D/synth" --layout kitti360 --sequences 0 --frames "$FRAMES" \
    --style "$STYLE" --blocks "$BLOCKS" --town "$TOWN" --route-seed "$ROUTE" --time-of-day 11 --seed 1
  "$BIN/liploc-synth" --out "$D/synth" --layout kitti360 --sequences 1 --frames "$FRAMES" \
    --style "$STYLE" --blocks "$BLOCKS" --town "$TOWN" --route-seed "$ROUTE" --time-of-day 17 \
    --lane-offset 1.5 --parked-cars-seed 5 --seed 2
fi
for s in 0 1; do
  [ -f "$D/frames-$s.mcap" ] || "$BIN/liploc-preprocess" --dataset kitti360 --root "$D/synth" \
    --sequence "$s" --camera-size 160x64 --out "$D/frames-$s.mcap"
done
[ -f "$D/run/model.safetensors" ] || "$BIN/liploc-train" --frames "$D/frames-0.mcap" --out "$D/run" \
  --model "$MODEL" --epochs "$EPOCHS" --batch "$BATCH" --camera-input "$CAMERA_INPUT" \
  --lidar-input "$LIDAR_INPUT" --lr-camera "$LR" --lr-lidar "$LR" --lr-head "$LR" $TRAIN_EXTRA
"$BIN/liploc-embed" --checkpoint "$D/run" --frames "$D/frames-1.mcap" --modality camera --out "$D/query.camera.emb.safetensors"
"$BIN/liploc-embed" --checkpoint "$D/run" --frames "$D/frames-0.mcap" --modality lidar --out "$D/map.lidar.emb.safetensors"
"$BIN/liploc-embed" --checkpoint "$D/run" --frames "$D/frames-1.mcap" --modality lidar --out "$D/query.lidar.emb.safetensors"
"$BIN/liploc-embed" --checkpoint "$D/run" --frames "$D/frames-0.mcap" --modality camera --out "$D/map.camera.emb.safetensors"
"$BIN/liploc-retrieve" --query "$D/query.camera.emb.safetensors" --database "$D/map.lidar.emb.safetensors" --k 25 --out "$D/2d3d.topk.safetensors"
"$BIN/liploc-retrieve" --query "$D/query.lidar.emb.safetensors" --database "$D/map.camera.emb.safetensors" --k 25 --out "$D/3d2d.topk.safetensors"
"$BIN/liploc-evaluate" --topk "$D/2d3d.topk.safetensors" --query "$D/query.camera.emb.safetensors" \
  --database "$D/map.lidar.emb.safetensors" --out "$D/report-2d3d" --name "demo (known map)" \
  --query-frames "$D/frames-1.mcap" --database-frames "$D/frames-0.mcap"
"$BIN/liploc-evaluate" --topk "$D/3d2d.topk.safetensors" --query "$D/query.lidar.emb.safetensors" \
  --database "$D/map.camera.emb.safetensors" --out "$D/report-3d2d" --name "demo (known map)" \
  --query-frames "$D/frames-1.mcap" --database-frames "$D/frames-0.mcap"
"$BIN/liploc-evaluate" table "$D/report-2d3d" "$D/report-3d2d" --out "$D/table.md"
echo
cat "$D/table.md"
echo
echo "pipeline time: $(( $(date +%s) - start )) s (reports in $D/report-2d3d, $D/report-3d2d)"
