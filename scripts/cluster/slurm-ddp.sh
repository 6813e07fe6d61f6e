#!/usr/bin/env bash
# Data-parallel liploc-train across Slurm nodes: one process per node, one model replica
# per GPU, gradients all-reduced and the contrastive loss's negatives gathered from every
# replica (burn's collective operations). Node 0 runs the orchestrator the nodes meet at
# and writes the run directory, which must be on a file system every node sees.
#   FRAMES="work/frames/03.mcap work/frames/04.mcap" sbatch scripts/cluster/slurm-ddp.sh
# BATCH is the whole batch over all replicas (nodes x GPUS); each replica holds
# BATCH / (nodes x GPUS) pairs of it. A requeued job (preemption, time limit) resumes.
# Held back: liploc-train refuses --nodes > 1 until burn-collective's node sync is fixed
# (docs/cluster.md, "Across nodes"); LIPLOC_ALLOW_NODES=1 lets it start with a fixed burn.
#SBATCH --job-name=liploc-ddp
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gres=gpu:4
#SBATCH --cpus-per-task=16
#SBATCH --time=24:00:00
#SBATCH --signal=TERM@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=logs/%x-%j.out
set -euo pipefail

WORK=${WORK:-$PWD/work/cluster}
BIN=${BIN:-$PWD/target/release}
GPUS=${GPUS:-4}
PORT=${PORT:-29500}
NODES=${SLURM_NNODES:-2}
BATCH=${BATCH:-$((32 * GPUS * NODES))}
EPOCHS=${EPOCHS:-50}

# The first node of the allocation runs the orchestrator; every node reads its address
# from LIPLOC_COORDINATOR (with --slurm, node count, rank and name come from Slurm).
head=$(scontrol show hostnames "${SLURM_JOB_NODELIST:?run this under sbatch}" | head -n 1)
export LIPLOC_COORDINATOR="$head:$PORT"
devices=$(seq -s, -f 'cuda:%g' 0 $((GPUS - 1)))

if [ -e "$WORK/run/state/latest" ]; then
  # A requeued job: go on from the last complete epoch (the config is the run's own).
  start=(--resume "$WORK/run")
else
  read -r -a frames <<< "${FRAMES:?set FRAMES to the training frames files}"
  start=(--frames "${frames[@]}" --out "$WORK/run" --force --epochs "$EPOCHS" --batch "$BATCH")
fi

# --signal=TERM@120 reaches every node's trainer 120 s before the time limit; the
# replicas agree to stop after the same step, node 0 keeps the last complete epoch, and
# all exit 75, which srun passes on.
code=0
srun --kill-on-bad-exit=1 "$BIN/liploc-train" "${start[@]}" --devices "$devices" --slurm -q || code=$?
if [ "$code" -eq 75 ]; then
  echo "liploc-train stopped for preemption; requeueing job ${SLURM_JOB_ID:-?}"
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
fi
exit "$code"
