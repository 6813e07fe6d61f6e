#!/usr/bin/env bash
# The GPU check, for a machine with one NVIDIA GPU and its driver but no Rust toolchain.
# `make gpu-carry` builds what it needs into target/gpu-carry/ on a build machine:
# xz-compressed CUDA builds of liploc-train and of the train-step bench, and a synthetic
# frames file. Copy target/gpu-carry to the GPU machine and run
#   bash scripts/gpu/check.sh target/gpu-carry
# It writes to $OUT (or ./gpu-out): nvidia-smi, the bench (ViT-S @224 batch 32, f32 and
# bf16), a 200-step smoke run, with two GPUs or more a data-parallel run beside a one-GPU
# run, and the exit code of each part, which are kept separate so that one failure does
# not hide the others.
set -u
CARRY=${1:?usage: check.sh CARRY_DIR}
OUT=${OUT:-gpu-out}
mkdir -p "$OUT" "$OUT/bin"
status() { echo "$1 rc=$2" | tee -a "$OUT/status.txt"; }

nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1
status nvidia-smi $?
for b in liploc-train train_step; do
    xz -dc "$CARRY/$b.xz" > "$OUT/bin/$b" && chmod +x "$OUT/bin/$b"
done

# 1. one training step of ViT-S @224, batch 32, f32 then bf16 (10 timed steps each)
LIPLOC_BENCH_DEVICE=cuda timeout 300 "$OUT/bin/train_step" > "$OUT/bench.txt" 2>&1
status bench $?

# 2. 200 steps on synthetic frames: 600 frames at batch 32 = 16 steps per epoch after the
#    10 % validation split, so 13 epochs (the loss should fall; metrics.jsonl has it)
timeout 240 "$OUT/bin/liploc-train" --frames "$CARRY/frames.mcap" --out "$OUT/smoke" \
    --model resnet_nano --camera-input-size 160x64 --lidar-input-size 160x32 --lr-camera 1e-3 \
    --lr-lidar 1e-3 --lr-head 1e-3 --batch 32 --epochs 13 --val-fraction 0.1 \
    --augment camera --device cuda > "$OUT/smoke.txt" 2>&1
status smoke $?
# 3. With two GPUs or more: 3 epochs of the smoke run data-parallel on every GPU and on one
#    GPU, at the same whole batch (16 per GPU); each run's pairs/s is in its metrics.jsonl.
gpus=$(nvidia-smi -L 2>/dev/null | grep -c '^GPU')
if [ "${gpus:-0}" -ge 2 ]; then
    all=$(seq -s, -f 'cuda:%g' 0 $((gpus - 1)))
    for run in "one --device cuda:0" "all --devices $all"; do
        read -r name flag devices <<< "$run"
        timeout 240 "$OUT/bin/liploc-train" --frames "$CARRY/frames.mcap" --out "$OUT/dp-$name" \
            --model resnet_nano --camera-input-size 160x64 --lidar-input-size 160x32 \
            --batch $((16 * gpus)) --epochs 3 --val-fraction 0.1 "$flag" "$devices" > "$OUT/dp-$name.txt" 2>&1
        status "dp-$name" $?
        rm -rf "$OUT/dp-$name/state"
    done
fi
rm -rf "$OUT/bin" "$OUT/smoke/state"
cat "$OUT/status.txt" "$OUT/bench.txt"; tail -5 "$OUT/smoke.txt"
