#!/usr/bin/env bash
# The cu130 variant of scripts/setup-libtorch.sh (which calls this; docs/design/libtorch.md §3.3):
# `setup-libtorch-cuda.sh DEST VERSION` provisions DEST = the cache's libtorch-VERSION-cu130 from
# PyPI: the wheel torch==VERSION (its libraries and headers under DEST/torch/) and the NVIDIA
# CUDA 13 wheels that wheel requires, at the versions it pins (read from its METADATA; the
# `cuda-toolkit[...]` pin resolved by pip), their libraries under DEST/nvidia/*/lib as the wheels
# lay them out, so that libtorch_cuda.so's RPATH ($ORIGIN/../../nvidia/…/lib) finds them.
# About 3.3 GB downloaded, 5 GB on disk. The same lock and the same one-rename publication as the
# cpu variant.
set -euo pipefail
dest="$1"
version="$2"
cache_root=$(dirname "$dest")
say() { echo "setup-libtorch: $*" >&2; }

valid() {
  [ -f "$1/torch/build-version" ] && [ "$(cat "$1/torch/build-version")" = "$version" ] &&
    [ -f "$1/torch/lib/libtorch_cuda.so" ] && [ -f "$1/torch/lib/libtorch_cpu.so" ] &&
    [ -d "$1/torch/include/torch" ] && [ -f "$1/nvidia/cu13/lib/libcudart.so.13" ] &&
    [ -f "$1/nvidia/cudnn/lib/libcudnn.so.9" ]
}

valid "$dest" && exit 0
exec 9>"$cache_root/.libtorch-$version.lock"
flock 9
valid "$dest" && exit 0
work=$(mktemp -d "$cache_root/.libtorch-build.XXXXXX")
trap 'rm -rf "$work"' EXIT
start=$(date +%s)
say "downloading torch==$version (about 530 MB) from PyPI"
python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$work/torch-wheel" "torch==$version"
# The wheel's own CUDA requirements on Linux: cuda-toolkit[...]==…, nvidia-cudnn-cu13==…, …
mapfile -t reqs < <(python3 - "$work/torch-wheel" <<'PY'
import glob, re, sys, zipfile
wheel = glob.glob(f"{sys.argv[1]}/torch-*.whl")[0]
with zipfile.ZipFile(wheel) as zf:
    meta = next(n for n in zf.namelist() if n.endswith(".dist-info/METADATA"))
    for line in zf.read(meta).decode().splitlines():
        m = re.match(r"Requires-Dist: ((?:cuda-toolkit|nvidia-)[^;]*)(;.*)?$", line)
        if m and "extra ==" not in (m.group(2) or ""):
            print(m.group(1).strip())
PY
)
[ "${#reqs[@]}" -gt 0 ] || { say "the torch wheel names no CUDA requirement"; exit 1; }
say "downloading the CUDA wheels it pins: ${reqs[*]}"
python3 -m pip download --quiet --only-binary=:all: -d "$work/wheels" "${reqs[@]}"
say "downloaded $(du -sh "$work" | cut -f1) in $(($(date +%s) - start)) s; extracting into $dest"
python3 - "$work" <<'PY'
import glob, os, sys, zipfile
work = sys.argv[1]
out = os.path.join(work, "libtorch")
def extract(zf, member, target):
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with zf.open(member) as src, open(target, "wb") as dst:
        while chunk := src.read(1 << 20):
            dst.write(chunk)
    os.chmod(target, 0o755 if ".so" in os.path.basename(target) else 0o644)
for wheel in glob.glob(os.path.join(work, "*", "*.whl")):
    with zipfile.ZipFile(wheel) as zf:
        for m in zf.namelist():
            if m.endswith("/"):
                continue
            torch_part = m.startswith("torch/include/") or (
                m.startswith("torch/lib/") and os.path.basename(m) != "libtorch_python.so")
            nvidia_lib = m.startswith("nvidia/") and "/lib/" in m
            if torch_part or nvidia_lib:
                extract(zf, m, os.path.join(out, m))
need = ["torch/lib/libtorch_cuda.so", "torch/lib/libtorch_cpu.so", "nvidia/cu13/lib/libcudart.so.13",
        "nvidia/cudnn/lib/libcudnn.so.9"]
missing = [n for n in need if not os.path.exists(os.path.join(out, n))]
if missing:
    sys.exit(f"setup-libtorch: the wheels lack {missing}")
PY
echo "$version" >"$work/libtorch/torch/build-version"
echo cu130 >"$work/libtorch/torch/variant"
rm -rf "$dest"
mv "$work/libtorch" "$dest"
say "libtorch $version (cu130) ready in $dest ($(du -sh "$dest" | cut -f1), $(($(date +%s) - start)) s)"
