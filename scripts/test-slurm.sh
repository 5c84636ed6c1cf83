#!/usr/bin/env bash
# The cluster scripts on a real single-node Slurm (scripts/slurm-local.sh), on synthetic data:
#   1. the prepare job array (scripts/slurm-prepare.sh) with N = 3 writes the shards of N = 1,
#      byte for byte;
#   2. an array task killed with SIGKILL mid-run and resubmitted still gives those bytes;
#   3. scripts/slurm-train.sh trains on 2 MPI ranks, and a 2-rank run killed with SIGKILL
#      after a checkpoint and resubmitted ends with the checkpoint bytes of an uninterrupted one.
# Needs root (it installs and starts the daemons); a few minutes. Arguments go to the cargo
# build of the `mpi` feature (e.g. --locked). Exits non-zero on any mismatch.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
if ! command -v mpicc >/dev/null || ! dpkg -s libclang-dev >/dev/null 2>&1; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openmpi-bin libopenmpi-dev libclang-dev pkg-config >/dev/null
fi
cargo build --features mpi "$@"
bin="${CARGO_TARGET_DIR:-$repo/target}/debug"
tmp="$(mktemp -d)"
trap '"$repo/scripts/slurm-local.sh" down "$tmp/slurm"; rm -rf "$tmp"' EXIT
eval "$(scripts/slurm-local.sh up "$tmp/slurm")"
export PATH="$bin:$PATH" MBF_PROGRESS_SECS=1000
# mpirun refuses root unless told (CI runs as root).
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
cd "$tmp"
fail() {
    echo "test-slurm: FAILED: $*" >&2
    exit 1
}

# The state of each task of job $1 once none is pending or running (Slurm keeps finished
# jobs for MinJobAge, 300 s, which is enough here: no accounting database needed).
wait_job() {
    while squeue -h -j "$1" 2>/dev/null | grep -q .; do sleep 0.5; done
    scontrol -o show job "$1" | grep -o 'JobState=[A-Z_]*' | sort | uniq -c
}
expect_done() {
    local states
    states="$(wait_job "$1")"
    grep -qv COMPLETED <<<"$states" && { cat ./*.log >&2; fail "job $1: $states"; }
    return 0
}

mbf-pipe synth --out data --scenes 6 --frames 81 --seed 3 --size 160x120 >/dev/null
prep=(--size 64 --splits train,valid,test --frames-per-file 1)
array() { # WORK N ARRAY
    DATA="$tmp/data" WORK="$tmp/$1" N="$2" PREPARE_ARGS="${prep[*]}" \
        sbatch --parsable --array="$3" --cpus-per-task=1 --mem=1G -o "$tmp/$1-%a.log" "$repo/scripts/slurm-prepare.sh"
}
for w in one three killed; do mbf-pipe pairs "$tmp/data" --out "$w" >/dev/null; done

# 1. N = 1 and N = 3.
expect_done "$(array one 1 1)"
expect_done "$(array three 3 1-3)"
mbf-pipe prepare --merge-index three >/dev/null
same() { # the shard files of work $1 are those of `one`
    local a=(one/shards/*) f
    ((${#a[@]} > 10)) || fail "only ${#a[@]} files in one/shards"
    for f in "${a[@]}"; do cmp -s "$f" "$1/shards/${f##*/}" || fail "$1/shards/${f##*/} differs from N = 1"; done
    [[ $(ls "$1/shards" | wc -l) == "${#a[@]}" ]] || fail "$1/shards holds other files than N = 1"
}
same three
echo "test-slurm: prepare array N = 3 gives the shards of N = 1 ($(ls one/shards | wc -l) files)"

# 2. Task 2 killed with SIGKILL once it has finished 10 of its files, then resubmitted.
j="$(array killed 3 2)"
until (($(ls killed/shards/*.done 2>/dev/null | wc -l) >= 10)); do
    squeue -h -j "$j" | grep -q . || fail "task 2 ended before it could be killed"
    sleep 0.02
done
scancel --signal=KILL --full "$j"
wait_job "$j" >/dev/null
grep -q 'frames in' killed-2.log && fail "task 2 finished before the kill reached it"
expect_done "$(array killed 3 1-3)"
mbf-pipe prepare --merge-index killed >/dev/null
same killed
echo "test-slurm: a killed and resubmitted array task gives the same shards"

# 3. Training on 2 ranks: small views (32 px) so that a step takes seconds.
mbf-pipe prepare "$tmp/data" --out small --size 32 --splits train,valid >/dev/null
train() { # OUT STEPS
    WORK="$tmp/small" OUT="$tmp/$1" TRAIN_ARGS="--batch 2 --max-steps $2 --val-every 100 --val-pairs 1 --checkpoint-every 1" \
        sbatch --parsable --ntasks=2 --cpus-per-task=1 --mem-per-cpu=2G -o "$tmp/$1-%j.log" "$repo/scripts/slurm-train.sh"
}
expect_done "$(train whole 3)"
grep -q 'train: 3 steps on 2 ranks' whole-*.log || { cat whole-*.log >&2; fail "no 2-rank run in the log"; }
[[ $(grep -c ',train,' whole/metrics.csv) == 3 ]] || fail "whole/metrics.csv: $(cat whole/metrics.csv)"
j="$(train part 3)"
until [[ -s part/last.safetensors ]]; do
    squeue -h -j "$j" | grep -q . || fail "the 2-rank run ended before its first checkpoint"
    sleep 0.1
done
scancel --signal=KILL --full "$j"
wait_job "$j" >/dev/null
grep -q 'train: 3 steps' part-*.log && fail "the 2-rank run finished before the kill reached it"
expect_done "$(train part 3)"
grep -q 'resumed at step' part-*.log || fail "the resubmitted run did not resume"
cmp whole/last.safetensors part/last.safetensors || fail "the resumed 2-rank run ends elsewhere"
echo "test-slurm: 2-rank training; killed and resubmitted, it ends with the uninterrupted checkpoint"
echo "test-slurm: 3 passed, 0 failed"
