#!/usr/bin/env bash
# Provisions libtorch 2.11.0 for this checkout from the package registries only (PyPI), in one of
# two variants (docs/design/libtorch.md §3):
#   cpu    the wheel torch==2.11.0 (no dependencies) trimmed to its CPU libraries, plus two small
#          CUDA runtime wheels whose libraries libtorch_cpu.so needs even on CPU (about 530 MB
#          downloaded, 500 MB on disk);
#   cu130  the same wheel's libraries, CUDA ones included, and the NVIDIA CUDA 13 wheels at the
#          versions that wheel pins, in the wheels' own folder layout (torch/lib beside
#          nvidia/*/lib), which libtorch_cuda.so finds through its own RPATH.
# `scripts/setup-libtorch.sh [cpu|cu130]`; without an argument the variant is
# scripts/torch-variant.sh's (MD4ALL_TORCH, else cu130 when an NVIDIA driver is loaded).
# `scripts/setup-libtorch.sh --root VARIANT` prints the LIBTORCH root of a variant and exits.
#
# Each variant is cached outside the checkout, versioned, and shared by every clone on the
# machine: ${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}/libtorch-2.11.0-VARIANT.
# Concurrent runs are serialised by a lock and the final directory appears by one rename, so a
# half-extracted libtorch is never visible.
#
# A user who already has libtorch 2.11 exports LIBTORCH; then this script only checks it.
# Afterwards the checkout holds `.libtorch` -> the variant's root, which .cargo/config.toml points
# at (the Makefile builds the cu130 variant in target/cu130 with LIBTORCH set to that root).
set -euo pipefail

TORCH_VERSION=2.11.0
CUDART_VERSION=13.0.96
CUPTI_VERSION=13.0.85
root=$(cd "$(dirname "$0")/.." && pwd)
link="$root/.libtorch"
cache_root="${MD4ALL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/md4all}"

say() { echo "setup-libtorch: $*" >&2; }

# The LIBTORCH root of a variant: the cpu tree itself, or the cu130 tree's torch/.
variant_root() {
  case "$1" in
    cpu) echo "$cache_root/libtorch-$TORCH_VERSION-cpu" ;;
    cu130) echo "$cache_root/libtorch-$TORCH_VERSION-cu130/torch" ;;
    *) say "unknown libtorch variant '$1': use cpu or cu130"; return 1 ;;
  esac
}

if [ "${1:-}" = "--root" ]; then
  variant_root "${2:?--root needs a variant}"
  exit 0
fi
variant="${1:-$("$root/scripts/torch-variant.sh")}"
variant_root "$variant" >/dev/null

if [ -n "${LIBTORCH:-}" ]; then
  if [ ! -f "$LIBTORCH/lib/libtorch_cpu.so" ] || [ ! -d "$LIBTORCH/include" ]; then
    say "LIBTORCH=$LIBTORCH has no lib/libtorch_cpu.so or include/: point it at a libtorch $TORCH_VERSION root, or unset it"
    exit 1
  fi
  say "using LIBTORCH=$LIBTORCH (set by you)"
  exit 0
fi

mkdir -p "$cache_root"
if [ "$variant" = cu130 ]; then
  "$root/scripts/setup-libtorch-cuda.sh" "$cache_root/libtorch-$TORCH_VERSION-cu130" "$TORCH_VERSION"
  dest=$(variant_root cu130)
  if [ "$(readlink "$link" 2>/dev/null)" != "$dest" ]; then
    ln -sfn "$dest" "$link.tmp.$$"
    mv -T "$link.tmp.$$" "$link"
  fi
  exit 0
fi
dest=$(variant_root cpu)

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
