#!/usr/bin/env bash
# Slurm job for data-parallel training over MPI: one rank per task, each with its slice of
# every batch (the batch must split evenly over the ranks) and its cores for threads; rank 0
# validates and writes the checkpoints and the log into OUT. Needs `mbf-pipe` built with
# `--features mpi` on PATH (or MBF=/path/to/mbf-pipe) and WORK on a shared file system.
#
#   WORK=/scratch/mbf OUT=/scratch/mbf/run TRAIN_ARGS="--batch 8 --epochs 14" \
#       sbatch --nodes=4 --ntasks-per-node=1 --cpus-per-task=32 scripts/slurm-train.sh
#
# A job that finds OUT/last.safetensors resumes from it, so resubmitting a failed or timed-out
# job (or `sbatch --requeue`) continues the run with the weights of an uninterrupted one.
#SBATCH --job-name=mbf-train
#SBATCH --ntasks=2
#SBATCH --cpus-per-task=8
#SBATCH --mem-per-cpu=2G
#SBATCH --time=48:00:00
#SBATCH --output=mbf-train-%j.log
set -euo pipefail
: "${WORK:?set WORK to the prepared work directory}"
: "${OUT:?set OUT to the run directory}"
: "${SLURM_NTASKS:?run under sbatch}"
resume=()
[[ -s "$OUT/last.safetensors" ]] && resume=(--resume)
# Open MPI launches the ranks through the allocation; no binding, so that each rank's
# threads spread over its cores.
exec mpirun -n "$SLURM_NTASKS" --bind-to none "${MBF:-mbf-pipe}" --jobs "${SLURM_CPUS_PER_TASK:-1}" \
    train --work "$WORK" --out "$OUT" "${resume[@]}" ${TRAIN_ARGS:-}
