#!/usr/bin/env bash
# The CUDA and NCCL headers that the NCCL path of data-parallel training needs at build time
# (`--features md4all-depth/nccl,md4all-forkgan/nccl`, crates/distributed/README.md): the CUDA
# libtorch includes ATen's CUDA headers, which include the CUDA runtime's, cuBLAS', cuSPARSE's,
# cuSOLVER's and NCCL's, and neither the torch wheel nor scripts/setup-libtorch.sh keeps those.
# They come from PyPI only: the include/ folders of the NVIDIA wheels below (CUDA 13, NCCL at the
# version torch 2.11.0 pins), merged into one CUDA_HOME-style folder in the cache shared by every
# clone: ${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}/cuda-headers-13.0. The libraries
# themselves are the cu130 libtorch's. Prints the folder (use it as CUDA_HOME).
set -euo pipefail
cache_root="${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}"
dest="$cache_root/cuda-headers-13.0"
say() { echo "setup-cuda-headers: $*" >&2; }
if [ -f "$dest/include/nccl.h" ] && [ -f "$dest/include/cuda_runtime_api.h" ]; then
  echo "$dest"
  exit 0
fi
mkdir -p "$cache_root"
work=$(mktemp -d "$cache_root/.cuda-headers.XXXXXX")
trap 'rm -rf "$work"' EXIT
wheels=(
  "nvidia-cuda-runtime==13.0.96" "nvidia-cuda-crt==13.0.88" "nvidia-cuda-cccl==13.0.85"
  "nvidia-nccl-cu13==2.28.9" "nvidia-cublas==13.1.2.11" "nvidia-cusparse==12.9.8.2"
  "nvidia-cusolver==12.4.2.4"
)
say "downloading the headers' wheels from PyPI: ${wheels[*]}"
python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$work/wheels" "${wheels[@]}"
python3 - "$work/wheels" "$work/out/include" <<'PY'
import pathlib, sys, zipfile
wheels, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
for whl in sorted(wheels.glob("*.whl")):
    with zipfile.ZipFile(whl) as z:
        for name in z.namelist():
            parts = name.split("/")
            # nvidia/<package>/include/<header path>
            if len(parts) > 3 and parts[0] == "nvidia" and parts[2] == "include" and not name.endswith("/"):
                target = out.joinpath(*parts[3:])
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(z.read(name))
PY
rm -rf "$dest"
mv "$work/out" "$dest"
say "headers ready in $dest"
echo "$dest"
