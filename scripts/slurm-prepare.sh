#!/usr/bin/env bash
# Slurm job array running `mbf-pipe prepare` over N shards of the scenes, then the index merge.
#
#   DATA=/data/scannet WORK=/scratch/mbf N=64 sbatch --array=1-64 scripts/slurm-prepare.sh
#   # after the array finishes (or as a dependent job):
#   mbf-pipe prepare --merge-index /scratch/mbf
#
# Run `mbf-pipe pairs "$DATA" --out "$WORK"` once before the array so that the runners do
# not all ingest at the same time (they would agree, but it wastes the cluster's time).
# Each runner writes only its own files; a rerun of a failed array task skips finished
# shard files and redoes the unfinished ones.
#SBATCH --job-name=mbf-prepare
#SBATCH --cpus-per-task=8
#SBATCH --mem=4G
#SBATCH --time=24:00:00
#SBATCH --output=mbf-prepare-%A_%a.log
set -euo pipefail
: "${DATA:?set DATA to the dataset root}"
: "${WORK:?set WORK to the shared work directory}"
: "${N:?set N to the number of array tasks}"
I="${SLURM_ARRAY_TASK_ID:?run as a job array (sbatch --array=1-N)}"
exec mbf-pipe --jobs "${SLURM_CPUS_PER_TASK:-8}" prepare "$DATA" --out "$WORK" --shard "$I/$N" ${PREPARE_ARGS:-}
