#!/usr/bin/env bash
# The ForkGAN quality benchmark on the synthetic world (docs/design/forkgan.md §8): a day→night
# translator trained on the `demo` world's sequences rendered at 128×384
# (benches/forkgan-world.toml), then `forkgan eval` against the world's oracle night twins, next
# to the untranslated day image and a per-channel histogram match. The model is the narrow `demo`
# preset (ngf/ndf 16, 2 discriminator scales) with the overrides in CONFIG (the schedule's length
# sets the run's time):
#   benches/forkgan-128x384-residual.toml  full frames, the residual translation, 3 epochs (684)
#   benches/forkgan-128x384.toml       full 128×384 frames, identity 0.5, 3 epochs (684 steps)
#   benches/forkgan-128x384-crop.toml  random 64×192 crops of them, identity 0.5, 10 epochs (2280)
#   benches/forkgan_synthetic.sh [OUT_RUN] [CONFIG] [THREADS]
set -euo pipefail
run=${1:-runs/bench-forkgan-night}
config=${2:-benches/forkgan-128x384.toml}
threads=${3:-2}
world=data/synth-forkgan-128x384
target/release/md4all-data synth --config benches/forkgan-world.toml --seed 0 --out "$world" > /dev/null
if [ -f "$run/config.toml" ]; then r=(--resume); else r=(--preset demo --config "$config"); fi
t0=$(date +%s)
target/release/forkgan train --domain night --threads "$threads" \
  --data "day=$world/train.jsonl,night=$world/gan-night.jsonl" --run "$run" "${r[@]}"
echo "trained in $(( $(date +%s) - t0 )) s"
target/release/forkgan eval --world "$world" --run "$run" --domain night --threads "$threads"
