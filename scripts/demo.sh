#!/usr/bin/env bash
# The README's main command (`make demo`): runs the md4all pipeline's stages that exist so far
# on the synthetic world, with the release binaries. Every stage skips work already done.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release
out=${DEMO_DIR:-demo}
mkdir -p "$out"

echo "== runtime"
"$bin/md4all-depth" info
