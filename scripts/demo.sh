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
FRAMES=${FRAMES:-700}
TOWN=${TOWN:-7}
ROUTE=${ROUTE:-3}
STYLE=${STYLE:-downtown}
BLOCKS=${BLOCKS:-5}
MODEL=${MODEL:-resnet_nano}
EPOCHS=${EPOCHS:-40}
BATCH=${BATCH:-32}
# Model input sizes, WxH like every image size in liploc.
CAMERA_INPUT_SIZE=${CAMERA_INPUT_SIZE:-160x64}
LIDAR_INPUT_SIZE=${LIDAR_INPUT_SIZE:-160x32}
LR=${LR:-1e-3}
# Training from scratch: the antialiased camera resize measured better here than the
# release's (docs/results/demo.md); use release to run the authors' weights.
CAMERA_RESIZE=${CAMERA_RESIZE:-antialias}
# Mapping drives along the same route, each under its own light (sequence 0 and 2, 3, ...);
# the query drive (sequence 1) comes later, in the evening.
MAP_TIMES=${MAP_TIMES:-"8 11 14"}
QUERY_TIME=${QUERY_TIME:-17}
TRAIN_EXTRA=${TRAIN_EXTRA:---augment camera --val-fraction 0.1}

mkdir -p "$D"
start=$(date +%s)
# The KITTI-360 layout: poses in one world frame shared by all drives (KITTI odometry
# poses start at the origin of each sequence, which would not compare across drives).
map_seqs=()
n=0
for t in $MAP_TIMES; do
  s=$([ "$n" -eq 0 ] && echo 0 || echo $((n + 1)))
  map_seqs+=("$s")
  n=$((n + 1))
  [ -f "$D/frames-$s.mcap" ] || [ -f "$D/synth-$s/synth.json" ] || "$BIN/liploc-synth" --out "$D/synth-$s" --layout kitti360 --sequences "$s" \
    --frame-count "$FRAMES" --style "$STYLE" --blocks "$BLOCKS" --town "$TOWN" --route-seed "$ROUTE" \
    --time-of-day "$t" --seed $((10 + n))
done
[ -f "$D/frames-1.mcap" ] || [ -f "$D/synth-1/synth.json" ] || "$BIN/liploc-synth" --out "$D/synth-1" --layout kitti360 --sequences 1 \
  --frame-count "$FRAMES" --style "$STYLE" --blocks "$BLOCKS" --town "$TOWN" --route-seed "$ROUTE" \
  --time-of-day "$QUERY_TIME" --lane-offset 1.5 --parked-cars-seed 5 --seed 2
# The raw worlds (1.4 GB a drive) are only the preprocessor's input and come back bit for
# bit from their seeds: they go once the frames exist, unless KEEP_SYNTH=1.
for s in "${map_seqs[@]}" 1; do
  [ -f "$D/frames-$s.mcap" ] || "$BIN/liploc-preprocess" --dataset kitti360 --root "$D/synth-$s" \
    --sequence "$s" --camera-size 160x64 --camera-resize "$CAMERA_RESIZE" --out "$D/frames-$s.mcap"
  [ -n "${KEEP_SYNTH:-}" ] || rm -rf "$D/synth-$s"
done
train_frames=()
for s in "${map_seqs[@]}"; do train_frames+=("$D/frames-$s.mcap"); done
[ -f "$D/run/model.safetensors" ] || "$BIN/liploc-train" --frames "${train_frames[@]}" --out "$D/run" \
  --model "$MODEL" --epochs "$EPOCHS" --batch "$BATCH" --camera-input-size "$CAMERA_INPUT_SIZE" \
  --lidar-input-size "$LIDAR_INPUT_SIZE" --lr-camera "$LR" --lr-lidar "$LR" --lr-head "$LR" $TRAIN_EXTRA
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
# Sequence fusion (liploc-retrieve --sequence-length): the query drive's last L frames
# matched along the map's, one table row per length. The length liploc-localize uses is
# fixed in advance (LOCALIZE_SEQUENCE_LENGTH), not picked from these scores: choosing it
# on the scored drive would be tuning on the test data.
LOCALIZE_SEQUENCE_LENGTH=${LOCALIZE_SEQUENCE_LENGTH:-10}
r1() { python3 -c 'import json, sys; print("%.3f" % json.load(open(sys.argv[1]))["directions"][0]["recall"]["recall"][0])' "$1/report.json"; }
echo "2D->3D recall@1 with sequence fusion (every length reported, none chosen):"
echo
echo "| sequence length | R@1 |"
echo "| --- | --- |"
echo "| 1 | $(r1 "$D/report-2d3d") |"
for l in ${SEQUENCE_LENGTHS:-3 5 10 20}; do
  "$BIN/liploc-retrieve" --query "$D/query.camera.emb.safetensors" --database "$D/map.lidar.emb.safetensors" \
    --k 25 --sequence-length "$l" --out "$D/2d3d.seq$l.topk.safetensors" -q
  "$BIN/liploc-evaluate" --topk "$D/2d3d.seq$l.topk.safetensors" --query "$D/query.camera.emb.safetensors" \
    --database "$D/map.lidar.emb.safetensors" --out "$D/report-2d3d-seq$l" --name "demo, sequence of $l" -q
  echo "| $l | $(r1 "$D/report-2d3d-seq$l") |"
done
echo
# The same job as a user has it: a map file of the mapping drive, and the query drive's
# camera images placed in it by liploc-localize (fused over LOCALIZE_SEQUENCE_LENGTH).
"$BIN/liploc-embed" map --checkpoint "$D/run" --frames "$D/frames-0.mcap" --out "$D/town.map.safetensors" -q
"$BIN/liploc-localize" --checkpoint "$D/run" --map "$D/town.map.safetensors" --frames "$D/frames-1.mcap" \
  --sequence-length "$LOCALIZE_SEQUENCE_LENGTH" --out "$D/localization" -q
python3 -c 'import json, sys; s = json.load(open(sys.argv[1]))["summary"]; print("liploc-localize: {} of {} query images within 20 m, median error {:.1f} m (sequence of {}, fixed in advance; {}/poses.jsonl, localization.mcap)".format(s["within_20m"], s["with_ground_truth"], s["median_error_m"], sys.argv[2], sys.argv[3]))' \
  "$D/localization/localization.json" "$LOCALIZE_SEQUENCE_LENGTH" "$D/localization"
echo
echo "pipeline time: $(( $(date +%s) - start )) s (reports in $D/report-2d3d, $D/report-3d2d)"
