#!/usr/bin/env bash
# The README's main command (`make demo`): runs the md4all pipeline's stages that exist so far
# on the synthetic world, with the release binaries. Every stage skips work already done, and a
# killed run resumes where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release
out=${DEMO_DIR:-demo}
gan_steps=${DEMO_GAN_STEPS:-300}
depth_steps=${DEMO_DEPTH_STEPS:-600}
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

# Depth: the day-clear baseline, md4all-AD and md4all-DD (teacher = the baseline) on the
# ForkGAN translations, each evaluated per condition on the test split.
translations=(--translations "$out/translated/night" --translations "$out/translated/day-rain")
depth_stage() { # name, extra args…
  local name=$1; shift
  local run="$out/runs/depth-$name"
  echo "== md4all-depth train $name ($depth_steps steps) -> $run"
  if [ -f "$run/config.toml" ]; then
    "$bin/md4all-depth" train --run "$run" --resume --max-steps "$depth_steps" > "$out/depth-$name.json"
  else
    "$bin/md4all-depth" train --preset demo --data "$out/world/train.jsonl" --run "$run" \
      --max-steps "$depth_steps" "$@" > "$out/depth-$name.json"
  fi
  if [ ! -f "$out/eval/$name.json" ] || [ "$run/checkpoints" -nt "$out/eval/$name.json" ]; then
    "$bin/md4all-depth" eval --run "$run" --manifest "$out/world/test.jsonl" --out "$out/eval/$name" > /dev/null
  fi
}
depth_stage baseline --method baseline
depth_stage ad --method ad "${translations[@]}"
depth_stage dd --method dd "${translations[@]}" --teacher "$out/runs/depth-baseline"
echo "== absRel, RMSE, δ1 per condition (test split, 80 m cap, metric scale from the velocity supervision)"
"$bin/md4all-depth" table --out "$out/results.md" \
  baseline="$out/eval/baseline.json" md4all-AD="$out/eval/ad.json" md4all-DD="$out/eval/dd.json"
echo "== the same, median-scaled per image"
"$bin/md4all-depth" table --mode gt --out "$out/results-median-scaled.md" \
  baseline="$out/eval/baseline.json" md4all-AD="$out/eval/ad.json" md4all-DD="$out/eval/dd.json"
echo "written: $out/results.md, $out/results-median-scaled.md, $out/eval/*.md"
