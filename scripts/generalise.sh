#!/usr/bin/env bash
# One lever of generalisation on the frames of data-manifests/synth_generalise.json: train
# on its 8 towns (16 drives), then score both held-out towns two ways, the paper's protocol
# (each drive's camera images against the same drive's scans) and cross-drive (a later
# drive, other light, lane and parked cars, against an earlier drive's scans), in both
# directions. Prints one JSON line per run (appended to $OUT/results.jsonl);
# scripts/generalise_table.py turns those into docs/results/generalisation.md's tables.
#
#   make table-synth_generalise                        (makes the frames, and the base run)
#   scripts/generalise.sh NAME SEED [liploc-train flags]
#   e.g. scripts/generalise.sh gem 1 --pooling gem
#
# Settings (variables): BIN, FRAMES (the manifest's frames folder), OUT, MODEL, EPOCHS, LR,
# BATCH, LIDAR_SIZE (WxH, default 160x32), AUGMENT (liploc-train --augment, default camera;
# empty: the recipe's own, as with --recipe unseen), TRAIN_SEQUENCES (default: all 16 training
# drives), SEQUENCE_LENGTH (default 1: single-frame retrieval; L > 1 scores
# liploc-retrieve's sequence fusion over L query frames instead, reported as NAME+seqL; a
# trained run is reused). Flags given after SEED are added to the training command (not
# ones set here).
set -euo pipefail
BIN=${BIN:-target/release}
FRAMES=${FRAMES:-work/synth_generalise/frames}
OUT=${OUT:-work/generalise}
MODEL=${MODEL:-resnet_nano}
EPOCHS=${EPOCHS:-20}
LR=${LR:-1e-3}
BATCH=${BATCH:-32}
LIDAR_SIZE=${LIDAR_SIZE:-160x32}
SEQ=${SEQUENCE_LENGTH:-1}
AUGMENT=${AUGMENT-camera}
[ $# -ge 2 ] || { echo "usage: $0 NAME SEED [liploc-train flags]" >&2; exit 2; }
name=$1 seed=$2
shift 2
run=$OUT/$name-s$seed
TRAIN_SEQUENCES=${TRAIN_SEQUENCES:-10 11 12 13 14 15 16 17 20 21 22 23 24 25 26 27}
train=()
for s in $TRAIN_SEQUENCES; do train+=("$FRAMES/$s.mcap"); done
for f in "${train[@]}" "$FRAMES"/{30,31,40,41}.mcap; do
  [ -f "$f" ] || { echo "$f missing: make the manifest's frames first (make table-synth_generalise)" >&2; exit 1; }
done
[ "$TRAIN_SEQUENCES" = "10 11 12 13 14 15 16 17 20 21 22 23 24 25 26 27" ] || TRAIN_SEQUENCES_NOTE=" drives: $TRAIN_SEQUENCES"
[ "$BATCH" = 32 ] || BATCH_NOTE=" BATCH=$BATCH"
[ "$LIDAR_SIZE" = 160x32 ] || BATCH_NOTE="${BATCH_NOTE:-} LIDAR_SIZE=$LIDAR_SIZE"
[ "$AUGMENT" = camera ] || BATCH_NOTE="${BATCH_NOTE:-} AUGMENT=$AUGMENT"
mkdir -p "$run"
# A run trained for fewer epochs is continued (--resume repeats an uninterrupted run
# exactly), so one run gives the recall-against-training-time curve; the seconds add up.
done_epochs=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["epoch"])' "$run/run/config.json" 2>/dev/null || echo 0)
if [ "$done_epochs" -lt "$EPOCHS" ]; then
  start=$(date +%s)
  if [ "$done_epochs" -gt 0 ]; then
    "$BIN/liploc-train" --resume "$run/run" --epochs "$EPOCHS" -q
  else
    "$BIN/liploc-train" --frames "${train[@]}" --out "$run/run" --force --model "$MODEL" --epochs "$EPOCHS" \
      --batch "$BATCH" --camera-input-size 160x64 --lidar-input-size "$LIDAR_SIZE" --lr-camera "$LR" --lr-lidar "$LR" \
      --lr-head "$LR" ${AUGMENT:+--augment "$AUGMENT"} --val-fraction 0.1 --seed "$seed" -q "$@"
    echo 0 > "$run/train-seconds"
  fi
  echo $(( $(cat "$run/train-seconds") + $(date +%s) - start )) > "$run/train-seconds"
  rm -rf "$run/emb"
fi
emb() { # sequence modality
  local e="$run/emb/$1.$2.emb.safetensors"
  [ -f "$e" ] || { mkdir -p "$run/emb"; "$BIN/liploc-embed" --checkpoint "$run/run" --frames "$FRAMES/$1.mcap" --modality "$2" --out "$e" -q; }
  echo "$e"
}
reports=()
for pair in 30:30 31:31 40:30 41:31; do
  q=${pair%:*} d=${pair#*:}
  for dir in 2d3d:camera:lidar 3d2d:lidar:camera; do
    IFS=: read -r tag qm dm <<< "$dir"
    qe=$(emb "$q" "$qm") de=$(emb "$d" "$dm")
    rep="$run/reports/$q-$d.$tag.seq$SEQ" topk="$run/$q-$d.$tag.seq$SEQ.topk.safetensors"
    "$BIN/liploc-retrieve" --query "$qe" --database "$de" --k 25 --sequence-length "$SEQ" --out "$topk" -q
    "$BIN/liploc-evaluate" --topk "$topk" --query "$qe" --database "$de" --out "$rep" \
      --name "$name seed $seed" --query-frames "$FRAMES/$q.mcap" --database-frames "$FRAMES/$d.mcap" -q
    reports+=("$rep/report.json")
  done
done
[ "$SEQ" = 1 ] || name="$name+seq$SEQ"
python3 - "$name" "$seed" "$(cat "$run/train-seconds")" "$EPOCHS" "MODEL=$MODEL LR=$LR${BATCH_NOTE:-}${TRAIN_SEQUENCES_NOTE:-} $*" "${reports[@]}" <<'PY' | tee -a "$OUT/results.jsonl"
import json, sys
name, seed, secs, epochs, flags, paths = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6:]
out = {"name": name, "seed": seed, "epochs": epochs, "train_s": secs, "flags": flags, "pairs": []}
for p in paths:
    d = json.load(open(p))["directions"][0]
    r, c = d["recall"]["recall"], d["recall"]["chance"]
    out["pairs"].append({"query": d["sequence"], "database": d["database_sequence"] or d["sequence"],
                         "direction": d["direction"], "r1": r[0], "r5": r[4], "r20": r[19], "chance_r1": c[0]})
print(json.dumps(out))
PY
