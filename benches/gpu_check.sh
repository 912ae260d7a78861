#!/usr/bin/env bash
# Every GPU check and benchmark in one go, on a machine with an NVIDIA GPU:
#   bash benches/gpu_check.sh [OUT_DIR]          (from the repository root; default gpu-out/)
# It prints the GPU and the binaries' view of CUDA (`info`), runs the CUDA end-to-end tests (AMP
# training, checkpoint and resume; `info` sees the GPU), and times ForkGAN's and the depth
# baseline's training steps against the PyTorch references in benches/ on the same GPU. It writes
# gpu.txt, info.txt, the tests' output, one JSON per benchmark (each with its .log) and
# summary.txt to OUT_DIR. Each step has a time limit, so one that hangs does not hold up the rest,
# and a failure does not stop the others. The timings compare with each other only within one run.
#
# The binaries: BIN if set; else gpu-bundle/bin (scripts/gpu-bundle.sh, CPU-built binaries that
# load the CUDA libtorch of TORCH_PYTHON's torch through LD_LIBRARY_PATH, docs/design/libtorch.md
# §6); else target/cu130/release (`make release` on this machine, the cu130 build, §3.5), whose
# CUDA tests run through cargo. TORCH_PYTHON (default python3) is the Python with PyTorch 2.11
# for the reference benchmarks; without PyTorch they are reported as not run.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu-out}
rm -rf "$out"
mkdir -p "$out"
py=${TORCH_PYTHON:-python3}
have_torch=true
"$py" -c 'import torch' 2>/dev/null || have_torch=false
if [ -n "${BIN:-}" ]; then
  bin=$BIN
elif [ -d gpu-bundle/bin ]; then
  bin=gpu-bundle/bin
  if ! $have_torch; then
    echo "gpu_check: gpu-bundle/ needs a CUDA PyTorch 2.11: set TORCH_PYTHON" >&2
    exit 1
  fi
  lib=$("$py" -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))')
  # That torch's libtorch_cpu.so and friends satisfy the binaries; their start-up dlopen of
  # libtorch_cuda.so (found there too) turns the GPU on (docs/design/libtorch.md §5, §6).
  export LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
else
  bin=target/cu130/release
fi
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

# A reference benchmark, or a line saying why it did not run.
pytorch_step() {
  if $have_torch; then
    step "$@"
  else
    echo "$1: not run ($py has no PyTorch; set TORCH_PYTHON)" | tee -a "$summary"
  fi
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv > "$out/gpu.txt" 2>&1
$have_torch && "$py" -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available(),
  torch.cuda.device_count(), "cudnn", torch.backends.cudnn.is_available())' >> "$out/gpu.txt" 2>&1
step "md4all-data info (must show CUDA)" 30 info.txt "$bin/md4all-data" info

# The CUDA tests (AMP train/checkpoint/resume; info sees the GPU), one thread each.
if [ -x "$bin/deps/amp" ]; then
  step "cuda-tests amp" 120 cuda-tests-amp.txt "$bin/deps/amp" --test-threads 1
  step "cuda-tests info" 45 cuda-tests-info.txt "$bin/deps/info" --test-threads 1
else
  step "cuda-tests (cargo)" 600 cuda-tests.txt make --no-print-directory gpu-tests
fi

# ForkGAN step time against PyTorch at 256×512 (the README's CPU comparison), batch 1, fp32,
# then with AMP; translate images/s at 320×576 (md4all's training size).
step "forkgan bench md4all 256x512" 60 forkgan-256x512.json \
  "$bin/forkgan" bench --device cuda --preset md4all --size 256x512 --steps 10
pytorch_step "pytorch forkgan 256x512" 60 forkgan-pytorch-256x512.json \
  "$py" benches/forkgan_pytorch.py --device cuda --size 256x512 --steps 10
step "forkgan bench md4all 256x512 amp" 60 forkgan-256x512-amp.json \
  "$bin/forkgan" bench --device cuda --amp --preset md4all --size 256x512 --steps 10
step "forkgan bench md4all 320x576" 60 forkgan-320x576.json \
  "$bin/forkgan" bench --device cuda --preset md4all --size 320x576 --steps 5

# Depth: the md4all preset (ResNet-18 at 320×576; batch 16 in the paper, 8 here) against the
# PyTorch reference.
step "md4all-depth bench baseline 320x576 b8" 60 depth-320x576.json \
  "$bin/md4all-depth" bench --device cuda --preset md4all --size 320x576 --batch 8 --steps 10
pytorch_step "pytorch depth 320x576 b8" 60 depth-pytorch-320x576.json \
  "$py" benches/depth_pytorch.py --device cuda --height 320 --width 576 --batch 8 --steps 10

# The loader feeding the GPU: every mode with 16 workers, host batches staged and converted on
# the GPU (to_device_ms_per_batch), then the baseline training on the prepared set with its data
# waits (data_wait_share).
step "md4all-data bench cuda 16 workers" 300 loader-cuda.json \
  "$bin/md4all-data" bench --device cuda --workers 16 --batches 20
step "md4all-depth bench baseline 320x576 b16 prepared" 300 depth-prepared.json \
  "$bin/md4all-depth" bench --device cuda --preset md4all --size 320x576 --batch 16 \
  --steps 10 --manifest data/bench-loader-900x1600-prepared-320x576-png/train.jsonl --workers 14

# Data-parallel training on the GPU: one rank of a job (the environment torchrun sets), so the
# gradients go through the process group: NCCL with binaries from `make release-nccl`, else Gloo
# on CUDA tensors.
step "md4all-depth train, 1-rank process group on cuda" 120 dist-1rank.json \
  env RANK=0 WORLD_SIZE=1 LOCAL_RANK=0 MASTER_ADDR=127.0.0.1 MASTER_PORT=29517 \
  "$bin/md4all-depth" train --device cuda --preset tiny --max-steps 4 --run "$out/dist-1rank-run"

cat "$summary"
