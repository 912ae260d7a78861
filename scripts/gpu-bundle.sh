#!/usr/bin/env bash
# Bundles, on the build machine (which needs cargo), everything benches/gpu_check.sh runs on a GPU
# machine, which needs no cargo, only a CUDA build of PyTorch 2.11 (e.g. the torch==2.11.0 wheel
# for CUDA with its nvidia-* dependencies) with the library path pointed at that torch's lib
# folder (docs/design/libtorch.md §6):
#   gpu-bundle/bin/{forkgan,md4all-data,md4all-depth}  the release binaries, stripped
#   gpu-bundle/bin/deps/{amp,info}                      the root package's end-to-end tests built
#                                                       with `--features cuda-tests`, stripped; their
#                                                       bin_path finds the binaries one folder up
# About 30 MB in all. Copy the repository with gpu-bundle/ to the GPU machine and run
# `TORCH_PYTHON=/path/to/python bash benches/gpu_check.sh` from its root there. gpu-bundle/ is
# ignored by git.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup-libtorch.sh
cargo build --workspace --release --bins
out=gpu-bundle/bin
rm -rf gpu-bundle
mkdir -p "$out/deps"
for b in forkgan md4all-data md4all-depth; do
  strip -o "$out/$b" "target/release/$b"
done
# The test executables cargo builds for tests/amp.rs and tests/info.rs, with the CUDA tests on.
cargo test -p md4all --features cuda-tests --test amp --test info --no-run --message-format=json \
  | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] == ["test"]:
        print(m["target"]["name"], m["executable"])
' | while read -r name exe; do
  strip -o "$out/deps/$name" "$exe"
done
ls "$out/deps/amp" "$out/deps/info" > /dev/null
du -sh gpu-bundle
