#!/usr/bin/env bash
# Every GPU check and benchmark in one go, on a GPU machine with a CUDA build of PyTorch 2.11
# (docs/design/libtorch.md §6). Run it from the repository root there, with gpu-bundle/ from
# scripts/gpu-bundle.sh beside it and TORCH_PYTHON naming that torch's Python. Writes what it
# measures to gpu-out/: gpu.txt, info.txt, the CUDA tests' output and one JSON per benchmark (each
# with its .log), and summary.txt; with $OUT set to a folder it also packs them into
# $OUT/gpu-check.tar.gz and copies summary.txt there. Each item has its own time limit (together
# 9 min 15 s) and a failure does not stop the rest. The numbers compare with each other only on
# the same machine, in the same run.
set -uo pipefail
cd "$(dirname "$0")/.."
out=gpu-out
rm -rf "$out"
mkdir -p "$out"
py=${TORCH_PYTHON:-/opt/torch/.venv/bin/python}
lib=$("$py" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')
# The venv's libtorch_cpu.so and friends satisfy our binaries; their own dlopen of
# libtorch_cuda.so (found here too) turns the GPU on (docs/design/libtorch.md §5, §6).
export LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
bin=gpu-bundle/bin
summary="$out/summary.txt"
: > "$summary"

step() { # step NAME SECONDS FILE COMMAND...: runs COMMAND with a limit, its stdout to FILE
  local name=$1 secs=$2 file=$3
  shift 3
  local t0=$SECONDS
  timeout "$secs" "$@" > "$out/$file" 2> "$out/$file.log"
  local rc=$?
  echo "$name: rc $rc, $((SECONDS - t0)) s -> $file" | tee -a "$summary"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
"$py" -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available(),
  torch.cuda.device_count(), "cudnn", torch.backends.cudnn.is_available())' >> "$out/gpu.txt" 2>&1
step "md4all-data info (must show CUDA)" 30 info.txt "$bin/md4all-data" info

# The CUDA tests (AMP train/checkpoint/resume; info sees the GPU), one thread each.
step "cuda-tests amp" 120 cuda-tests-amp.txt "$bin/deps/amp" --test-threads 1
step "cuda-tests info" 45 cuda-tests-info.txt "$bin/deps/info" --test-threads 1

# ForkGAN step time against PyTorch at 256×512 (the README's CPU comparison), batch 1, fp32,
# then with AMP; translate images/s at 320×576 (md4all's training size).
step "forkgan bench md4all 256x512" 60 forkgan-256x512.json \
  "$bin/forkgan" bench --device cuda --preset md4all --size 256x512 --steps 10
step "pytorch forkgan 256x512" 60 forkgan-pytorch-256x512.json \
  "$py" benches/forkgan_pytorch.py --device cuda --size 256x512 --steps 10
step "forkgan bench md4all 256x512 amp" 60 forkgan-256x512-amp.json \
  "$bin/forkgan" bench --device cuda --amp --preset md4all --size 256x512 --steps 10
step "forkgan bench md4all 320x576" 60 forkgan-320x576.json \
  "$bin/forkgan" bench --device cuda --preset md4all --size 320x576 --steps 5

# Depth: the md4all preset (ResNet-18 at 320×576; batch 16 in the paper, 8 here) against the
# PyTorch reference.
step "md4all-depth bench baseline 320x576 b8" 60 depth-320x576.json \
  "$bin/md4all-depth" bench --device cuda --preset md4all --size 320x576 --batch 8 --steps 10
step "pytorch depth 320x576 b8" 60 depth-pytorch-320x576.json \
  "$py" benches/depth_pytorch.py --device cuda --height 320 --width 576 --batch 8 --steps 10

cat "$summary"
if [ -n "${OUT:-}" ]; then
  tar czf "$OUT/gpu-check.tar.gz" "$out"
  cp "$summary" "$OUT/summary.txt"
fi
