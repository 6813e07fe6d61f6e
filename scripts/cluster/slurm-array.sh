#!/usr/bin/env bash
# liploc on a Slurm cluster: preprocess and embed as job arrays sharded with --shard,
# training on one GPU node, then retrieve and evaluate (and, with MAP_FRAMES set, a
# localisation map built as an array with --shard and merged). Submit the whole chain with
#   bash scripts/cluster/slurm-array.sh submit
# Each stage runs the same script with a stage name; only the stage CLIs are called.
#SBATCH --job-name=liploc
#SBATCH --output=logs/%x-%A_%a.out
set -euo pipefail

: "${KITTI_ROOT:?set KITTI_ROOT to the KITTI odometry root}"
WORK=${WORK:-$PWD/work/cluster}
BIN=${BIN:-$PWD/target/release}
SEQ=${SEQ:-08}
TRAIN_SEQS=${TRAIN_SEQS:-"03 04 05 06 07"}
SHARDS=${SHARDS:-8}
SHARD=${SLURM_ARRAY_TASK_ID:-0}

stage=${1:-submit}
case "$stage" in
  submit)
    mkdir -p logs "$WORK"
    pre=$(sbatch --parsable --array=0-$((SHARDS - 1)) --cpus-per-task=8 --time=02:00:00 "$0" preprocess)
    merge=$(sbatch --parsable --dependency=afterok:"$pre" --cpus-per-task=2 --time=00:30:00 "$0" merge-frames)
    # Preemptible: SIGTERM to this script 120 s before the time limit (or on preemption),
    # forwarded to liploc-train, which stops after its current step (exit 75); the job
    # then requeues itself and the next start resumes the run.
    train=$(sbatch --parsable --dependency=afterok:"$merge" --gres=gpu:1 --cpus-per-task=8 --time=24:00:00 \
      --signal=B:TERM@120 --requeue --open-mode=append "$0" train)
    emb=$(sbatch --parsable --dependency=afterok:"$train" --array=0-$((SHARDS - 1)) --cpus-per-task=8 --time=01:00:00 "$0" embed)
    sbatch --dependency=afterok:"$emb" --cpus-per-task=8 --time=00:30:00 "$0" evaluate
    if [ -n "${MAP_FRAMES:-}" ]; then
      # A localisation map of the mapping drives, built in shards and merged.
      maps=$(sbatch --parsable --dependency=afterok:"$train" --array=0-$((SHARDS - 1)) --cpus-per-task=8 --time=01:00:00 "$0" map)
      sbatch --dependency=afterok:"$maps" --cpus-per-task=2 --time=00:30:00 "$0" merge-map
    fi
    ;;
  preprocess)
    # Shard I of N of every sequence: frame number mod N == I.
    for s in $TRAIN_SEQS $SEQ; do
      "$BIN/liploc-preprocess" --dataset kitti --root "$KITTI_ROOT" --sequence "$s" \
        --shard "$SHARD/$SHARDS" --threads "${SLURM_CPUS_PER_TASK:-8}" -q \
        --out "$WORK/frames/$s.shard$SHARD.mcap"
    done
    ;;
  merge-frames)
    # Training reads every shard file directly; nothing to merge but a list.
    ls "$WORK"/frames/*.mcap > "$WORK/frames.list"
    ;;
  train)
    train_files=()
    for s in $TRAIN_SEQS; do train_files+=("$WORK"/frames/"$s".shard*.mcap); done
    if [ -e "$WORK/run/state/latest" ]; then
      # A requeued job: go on from the last complete epoch.
      cmd=("$BIN/liploc-train" --resume "$WORK/run")
    else
      cmd=("$BIN/liploc-train" --frames "${train_files[@]}" --out "$WORK/run" --force --device cuda --epochs 50 --batch 32)
    fi
    "${cmd[@]}" &
    child=$!
    # Slurm's --signal=B:TERM reaches this shell only: pass it on, then wait for the
    # trainer to finish its step (bash runs the trap once `wait` is interrupted).
    trap 'kill -TERM "$child" 2>/dev/null' TERM
    code=0
    wait "$child" || code=$?
    if [ "$code" -gt 128 ] && kill -0 "$child" 2>/dev/null; then
      code=0
      wait "$child" || code=$?
    fi
    if [ "$code" -eq 75 ]; then
      echo "liploc-train stopped for preemption; requeueing job ${SLURM_JOB_ID:-?}"
      [ -n "${SLURM_JOB_ID:-}" ] && scontrol requeue "$SLURM_JOB_ID"
      exit 0
    fi
    exit "$code"
    ;;
  embed)
    for m in camera lidar; do
      "$BIN/liploc-embed" --checkpoint "$WORK/run" --frames "$WORK/frames/$SEQ.shard$SHARD.mcap" \
        --modality "$m" --out "$WORK/emb/$SEQ.$m.shard$SHARD.safetensors" -q
    done
    ;;
  map)
    # MAP_FRAMES: whole-drive frames files of the mapping drives; shard I of N of each.
    read -r -a map_frames <<< "${MAP_FRAMES:?set MAP_FRAMES to the frames files of the mapping drives}"
    "$BIN/liploc-embed" map --checkpoint "$WORK/run" --frames "${map_frames[@]}" \
      --shard "$SHARD/$SHARDS" --threads "${SLURM_CPUS_PER_TASK:-8}" -q --out "$WORK/maps/town.shard$SHARD.map.safetensors"
    ;;
  merge-map)
    "$BIN/liploc-embed" merge --out "$WORK/maps/town.map.safetensors" "$WORK"/maps/town.shard*.map.safetensors
    ;;
  evaluate)
    for m in camera lidar; do
      "$BIN/liploc-embed" merge --out "$WORK/emb/$SEQ.$m.safetensors" "$WORK"/emb/"$SEQ"."$m".shard*.safetensors
    done
    "$BIN/liploc-retrieve" --query "$WORK/emb/$SEQ.camera.safetensors" --database "$WORK/emb/$SEQ.lidar.safetensors" \
      --k 25 --out "$WORK/topk/$SEQ.2d3d.safetensors"
    "$BIN/liploc-evaluate" --topk "$WORK/topk/$SEQ.2d3d.safetensors" --query "$WORK/emb/$SEQ.camera.safetensors" \
      --database "$WORK/emb/$SEQ.lidar.safetensors" --out "$WORK/reports/$SEQ.2d3d"
    ;;
  *)
    echo "unknown stage $stage (submit, preprocess, merge-frames, train, embed, evaluate, map, merge-map)" >&2
    exit 2
    ;;
esac
