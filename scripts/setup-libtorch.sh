#!/usr/bin/env bash
# Provisions libtorch 2.11.0 for this checkout from the package registries only (PyPI):
# the wheel torch==2.11.0 (no dependencies) plus two small CUDA runtime wheels whose libraries
# libtorch_cpu.so needs even on CPU. See docs/design/libtorch.md §3.
#
# The trimmed libtorch is cached outside the checkout, versioned, and shared by every clone on
# the machine: ${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}/libtorch-2.11.0-cpu.
# Concurrent runs are serialised by a lock and the final directory appears by one rename, so a
# half-extracted libtorch is never visible.
#
# A user who already has libtorch 2.11 exports LIBTORCH; then this script only checks it.
# Afterwards the checkout holds `.libtorch` -> the cache, which .cargo/config.toml points at.
set -euo pipefail

TORCH_VERSION=2.11.0
CUDART_VERSION=13.0.96
CUPTI_VERSION=13.0.85
root=$(cd "$(dirname "$0")/.." && pwd)
link="$root/.libtorch"

say() { echo "setup-libtorch: $*" >&2; }

if [ -n "${LIBTORCH:-}" ]; then
  if [ ! -f "$LIBTORCH/lib/libtorch_cpu.so" ] || [ ! -d "$LIBTORCH/include" ]; then
    say "LIBTORCH=$LIBTORCH has no lib/libtorch_cpu.so or include/: point it at a libtorch $TORCH_VERSION root, or unset it"
    exit 1
  fi
  say "using LIBTORCH=$LIBTORCH (set by you)"
  exit 0
fi

cache_root="${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}"
dest="$cache_root/libtorch-$TORCH_VERSION-cpu"
mkdir -p "$cache_root"

valid() {
  [ -f "$1/build-version" ] && [ "$(cat "$1/build-version")" = "$TORCH_VERSION" ] &&
    [ -f "$1/lib/libtorch_cpu.so" ] && [ -f "$1/lib/libcudart.so.13" ] && [ -d "$1/include/torch" ]
}

if ! valid "$dest"; then
  exec 9>"$cache_root/.libtorch-$TORCH_VERSION.lock"
  flock 9
  if ! valid "$dest"; then
    work=$(mktemp -d "$cache_root/.libtorch-build.XXXXXX")
    trap 'rm -rf "$work"' EXIT
    say "downloading torch==$TORCH_VERSION (about 530 MB) and the CUDA runtime wheels from PyPI"
    python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$work/wheels" \
      "torch==$TORCH_VERSION" "nvidia-cuda-runtime==$CUDART_VERSION" "nvidia-cuda-cupti==$CUPTI_VERSION"
    say "extracting include/ and the CPU libraries into $dest"
    python3 - "$work" <<'PY'
import glob, os, sys, zipfile
work = sys.argv[1]
out = os.path.join(work, "libtorch")
os.makedirs(os.path.join(out, "lib"))
# libtorch_cuda.so stays out on purpose: torch-sys links it whenever it is present
# (docs/design/libtorch.md §3.2).
keep_libs = {"libtorch_cpu.so", "libtorch.so", "libc10.so", "libgomp.so.1"}
keep_cuda = {"libcudart.so.13", "libcupti.so.13"}
def extract(zf, member, target):
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with zf.open(member) as src, open(target, "wb") as dst:
        while chunk := src.read(1 << 20):
            dst.write(chunk)
    os.chmod(target, 0o755 if target.endswith((".so", ".so.1", ".so.13")) else 0o644)
found = set()
for wheel in glob.glob(os.path.join(work, "wheels", "*.whl")):
    with zipfile.ZipFile(wheel) as zf:
        for m in zf.namelist():
            if m.endswith("/"):
                continue
            base = os.path.basename(m)
            if m.startswith("torch/include/"):
                extract(zf, m, os.path.join(out, m[len("torch/"):]))
            elif m.startswith("torch/lib/") and base in keep_libs:
                extract(zf, m, os.path.join(out, "lib", base)); found.add(base)
            elif m.startswith("nvidia/") and "/lib/" in m and base in keep_cuda:
                extract(zf, m, os.path.join(out, "lib", base)); found.add(base)
missing = (keep_libs | keep_cuda) - found
if missing:
    sys.exit(f"setup-libtorch: the wheels lack {sorted(missing)}")
PY
    echo "$TORCH_VERSION" >"$work/libtorch/build-version"
    rm -rf "$dest"
    mv "$work/libtorch" "$dest"
    say "libtorch $TORCH_VERSION ready in $dest"
  fi
  flock -u 9
fi

# The checkout's link to the cache; replaced atomically so a concurrent build never sees none.
if [ "$(readlink "$link" 2>/dev/null)" != "$dest" ]; then
  ln -sfn "$dest" "$link.tmp.$$"
  mv -T "$link.tmp.$$" "$link"
fi
