#!/usr/bin/env bash
# Measures the shipped model's table (models/README.md): the held-out TUM fr1/rpy frames 450-722
# (manifests/tum-heldout-splits.txt) at view spacings 20 and 60 (pairs starting every 5 frames),
# for identity, ICP, point-to-plane ICP, FPFH, the untrained network and a checkpoint.
#   scripts/eval-shipped-model.sh [CHECKPOINT] [OUT_DIR]
# Needs ../shared (or MBF_SHARED) for the TUM sequence; MBF_BIN picks the binary.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
ckpt="$(realpath "${1:-$repo/models/pointmbf-cpu.safetensors}")"
out="$(realpath -m "${2:-$repo/../runs-pretrain/eval-shipped}")"
shared="${MBF_SHARED:-$repo/../shared}"
bin="${MBF_BIN:-$repo/target/release/mbf-pipe}"
seq="$shared/fixtures/tum/rgbd_dataset_freiburg1_rpy"
[ -d "$seq" ] || { echo "no TUM sequence at $seq" >&2; exit 1; }
mkdir -p "$out/data"
ln -sfn "$(realpath "$seq")" "$out/data/rgbd_dataset_freiburg1_rpy"
tables=()
for s in 20 60; do
  "$bin" prepare "$out/data" --out "$out/s$s" --split-file "$repo/manifests/tum-heldout-splits.txt" \
    --spacing "$s" --stride 5 --splits test
  for m in identity icp icp-plane fpfh; do
    "$bin" eval --work "$out/s$s" --method "$m" --out "$out/s$s-$m.parquet"
  done
  "$bin" eval --work "$out/s$s" --method pointmbf --out "$out/s$s-untrained.parquet"
  "$bin" eval --work "$out/s$s" --method pointmbf --checkpoint "$ckpt" --out "$out/s$s-model.parquet"
  "$bin" report "$out"/s$s-{identity,icp,icp-plane,fpfh,untrained,model}.parquet --table1 --out "$out/table1-s$s.md"
  tables+=("$out/table1-s$s.md")
done
for t in "${tables[@]}"; do echo "== $t"; cat "$t"; done
