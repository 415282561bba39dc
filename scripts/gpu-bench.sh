#!/usr/bin/env bash
# The GPU learner's benchmarks, as one script for a machine with an NVIDIA GPU (docs/benchmarks.md,
# "The learner on a GPU"). Prints JSON lines and writes them to ${OUT:-.}/gpu-bench.jsonl.
#
#   bash scripts/gpu-bench.sh            # build with --features wgpu, then every benchmark
#
# 1. `sitecrew bench learner` on wgpu and on flex at hidden 64 / 256 / 1024 × batch 8,192 / 65,536,
#    and the PyTorch peer (scripts/torch_update.py) on the same GPU where python3 has torch.
# 2. The whole loop: `sitecrew bench train --device wgpu --actors 14` (learner on the GPU, actors
#    on the other cores) and the same with the CPU learner, 60 s each.
# Needs the Vulkan loader and the NVIDIA driver's ICD (see README, "The learner on a GPU"):
# `vulkaninfo --summary` (Debian `vulkan-tools`) shows what the loader finds.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-.}/gpu-bench.jsonl"
: >"$out"
emit() { tee -a "$out"; }

cargo build --release -p sitecrew --features wgpu 2>&1 | tail -3
bin=target/release/sitecrew
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null | sed 's/^/# gpu: /'
nproc | sed 's/^/# cores: /'

for hidden in 64 256 1024; do
  for batch in 8192 65536; do
    runs=7
    [ "$batch" -gt 8192 ] && runs=5
    "$bin" bench learner --device wgpu --hidden "$hidden" --batch "$batch" --runs "$runs" --json | emit
    # flex is single-threaded here: only the shapes it finishes in a few seconds per update.
    if [ $((hidden * hidden / 64 * batch / 64)) -le $((256 * 256 / 64 * 8192 / 64)) ]; then
      "$bin" bench learner --device cpu --hidden "$hidden" --batch "$batch" --runs 3 --json | emit
    fi
    if python3 -c 'import torch; assert torch.cuda.is_available()' 2>/dev/null; then
      python3 scripts/torch_update.py --device cuda --hidden "$hidden" --batch "$batch" --runs "$runs" | emit
    fi
  done
done

"$bin" bench train --device wgpu --actors 14 --seconds 60 --json | emit
"$bin" bench train --device cpu --actors 14 --seconds 60 --json | emit
