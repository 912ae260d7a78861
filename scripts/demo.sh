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

echo "== synthetic world (tiny preset) -> $out/world"
"$bin/md4all-data" synth --preset tiny --seed 0 --out "$out/world" --preview > "$out/synth.json"
for m in train val test gan-night gan-day-rain; do
  "$bin/md4all-data" check "$out/world/$m.jsonl"
done
echo "contact sheet: $out/world/contact-sheet.png"
echo "next stages (ForkGAN, depth training, evaluation) are not built yet"
