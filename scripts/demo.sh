#!/usr/bin/env bash
# The README's main command (`make demo`): runs the md4all pipeline's stages that exist so far
# on the synthetic world, with the release binaries. Every stage skips work already done, and a
# killed run resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release
out=${DEMO_DIR:-demo}
gan_steps=${DEMO_GAN_STEPS:-300}
mkdir -p "$out"

echo "== runtime"
"$bin/md4all-depth" info

echo "== synthetic world (tiny preset) -> $out/world"
"$bin/md4all-data" synth --preset tiny --seed 0 --out "$out/world" --preview > "$out/synth.json"
for m in train val test gan-night gan-day-rain; do
  "$bin/md4all-data" check "$out/world/$m.jsonl"
done
echo "contact sheet: $out/world/contact-sheet.png"

# ForkGAN day→night and day→rain (the narrow demo preset), then the easy training set translated.
for domain in night day-rain; do
  run="$out/runs/forkgan-$domain"
  echo "== forkgan train --domain $domain ($gan_steps steps) -> $run"
  if [ -f "$run/config.toml" ]; then
    "$bin/forkgan" train --domain "$domain" --run "$run" --resume --max-steps "$gan_steps" > "$out/forkgan-$domain.json"
  else
    "$bin/forkgan" train --domain "$domain" --run "$run" --preset demo --max-steps "$gan_steps" \
      --data "day=$out/world/train.jsonl,$domain=$out/world/gan-$domain.jsonl" > "$out/forkgan-$domain.json"
  fi
  echo "== forkgan translate (train set -> $out/translated/$domain)"
  "$bin/forkgan" translate --domain "$domain" --run "$run" --in "$out/world/train.jsonl" --out "$out/translated/$domain" > /dev/null
  echo "== forkgan eval ($domain, against the oracle)"
  "$bin/forkgan" eval --domain "$domain" --run "$run" --world "$out/world"
done
echo "next stages (depth training, evaluation per condition) are not built yet"
