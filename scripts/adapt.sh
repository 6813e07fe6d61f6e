#!/usr/bin/env bash
# Adaptation to the mapped area, measured: a trained run, the frames of the drive that made
# the map and those of a later query drive; recall@1 at 20 m of the query drive against the
# map drive, 2D->3D (camera -> LiDAR map) and 3D->2D, with the trained run as it is and
# after `liploc-train --from RUN --frames MAP` (the map drive's own camera and LiDAR pairs,
# no poses used). Prints a markdown table row per model and the adaptation's seconds. With
# ELSEWHERE=MAP2.mcap:QUERY2.mcap, both models are also scored at another place, which
# the adaptation never saw: what the adapted model forgot of the general one.
#
#   scripts/adapt.sh NAME BASE_RUN MAP.mcap QUERY.mcap OUT [liploc-train flags for the adaptation]
#   e.g. scripts/adapt.sh demo work/demo/run work/demo/frames-0.mcap work/demo/frames-1.mcap work/adapt
#
# Settings (variables): BIN, ELSEWHERE. A second call with the same OUT and NAME reuses what exists.
set -euo pipefail
BIN=${BIN:-target/release}
[ $# -ge 5 ] || { echo "usage: $0 NAME BASE_RUN MAP.mcap QUERY.mcap OUT [liploc-train flags]" >&2; exit 2; }
name=$1 base=$2 map=$3 query=$4 out=$5
shift 5
mkdir -p "$out"
adapted=$out/$name.adapted
if [ ! -f "$adapted/model.safetensors" ]; then
  start=$(date +%s.%N)
  "$BIN/liploc-train" --from "$base" --frames "$map" --out "$adapted" --force -q "$@"
  python3 -c 'import sys; print("%.1f" % (float(sys.argv[2]) - float(sys.argv[1])))' "$start" "$(date +%s.%N)" > "$adapted.seconds"
fi
r1() { python3 -c 'import json, sys; print("%.3f" % json.load(open(sys.argv[1]))["directions"][0]["recall"]["recall"][0])' "$1/report.json"; }
score() { # run tag map query -> "R@1 2D->3D | R@1 3D->2D"
  local run=$1 tag=$2 map=$3 query=$4 e=$out/$name.$2 row=()
  mkdir -p "$e"
  for dir in 2d3d:camera:lidar 3d2d:lidar:camera; do
    IFS=: read -r d qm dm <<< "$dir"
    [ -f "$e/q.$qm.emb.safetensors" ] || "$BIN/liploc-embed" --checkpoint "$run" --frames "$query" --modality "$qm" --out "$e/q.$qm.emb.safetensors" -q
    [ -f "$e/m.$dm.emb.safetensors" ] || "$BIN/liploc-embed" --checkpoint "$run" --frames "$map" --modality "$dm" --out "$e/m.$dm.emb.safetensors" -q
    "$BIN/liploc-retrieve" --query "$e/q.$qm.emb.safetensors" --database "$e/m.$dm.emb.safetensors" --k 25 --index exact --out "$e/$d.topk.safetensors" -q
    "$BIN/liploc-evaluate" --topk "$e/$d.topk.safetensors" --query "$e/q.$qm.emb.safetensors" --database "$e/m.$dm.emb.safetensors" \
      --out "$e/report-$d" --name "$name $tag" --query-frames "$query" --database-frames "$map" -q
    row+=("$(r1 "$e/report-$d")")
  done
  echo "${row[0]} | ${row[1]}"
}
row() { # run tag
  local r
  r="$(score "$1" "$2" "$map" "$query")"
  if [ -n "${ELSEWHERE:-}" ]; then r="$r | $(score "$1" "$2.elsewhere" "${ELSEWHERE%%:*}" "${ELSEWHERE#*:}")"; fi
  echo "$r"
}
if [ -n "${ELSEWHERE:-}" ]; then
  echo "| $name | R@1 2D->3D | R@1 3D->2D | elsewhere R@1 2D->3D | elsewhere R@1 3D->2D |"
  echo "| --- | ---: | ---: | ---: | ---: |"
else
  echo "| $name | R@1 2D->3D | R@1 3D->2D |"
  echo "| --- | ---: | ---: |"
fi
echo "| trained run | $(row "$base" base) |"
echo "| adapted on the map drive ($(cat "$adapted.seconds") s) | $(row "$adapted" adapted) |"
