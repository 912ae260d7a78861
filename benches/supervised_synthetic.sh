#!/usr/bin/env bash
# The supervised benchmark on the synthetic world (docs/experiments/depth-synthetic.md) (small preset, 96×320, the narrow demo preset):
# supervised AdaBins trained on day-clear only, on day-clear + day-rain (whose LiDAR carries the
# rain artifacts: false far returns through the wet road, drop-outs), and supervised md4all-AD
# (day-clear inputs or their oracle rain translations with p = 0.5, always the day-clear LiDAR).
# Every run takes the same number of steps; each is evaluated per condition on the test split
# against the LiDAR (what a real dataset gives) and against the clean dense depth.
#   benches/supervised_synthetic.sh [OUT_DIR] [EPOCHS_OF_THE_DAY_CLEAR_SET] [WORLD_CONFIG] [SEED]
# WORLD_CONFIG (default: the `small` preset) is a world TOML at 96×320, e.g.
# pipelines/reproduction-world.toml (60 % false far returns on the wet road) or
# benches/wet-world.toml (80 %); it is rendered into data/synth-<its file stem>.
set -euo pipefail
out=${1:-runs/bench-supervised}
epochs=${2:-14}
world_config=${3:-}
seed=${4:-0}
bin=target/release/md4all-depth
common=(--method supervised --synth-preset small --preset demo --size 96x320 --seed "$seed")
mkdir -p "$out"
if [ -n "$world_config" ]; then
  world=data/synth-$(basename "$world_config" .toml)
  target/release/md4all-data synth --config "$world_config" --seed 0 --out "$world" > /dev/null
else
  world=data/synth-small
  target/release/md4all-data synth --preset small --seed 0 --out "$world" > /dev/null
fi
stage() { # name, epochs, extra args…
  local name=$1 ep=$2; shift 2
  if [ -f "$out/$name/config.toml" ]; then
    $bin train --run "$out/$name" --resume > "$out/$name.json"
  else
    $bin train "${common[@]}" --epochs "$ep" --run "$out/$name" "$@" > "$out/$name.json"
  fi
  for gt in lidar dense; do
    $bin eval --run "$out/$name" --manifest "$world/test.jsonl" --ground-truth "$gt" --out "$out/eval-$name-$gt" > /dev/null
  done
}
# train-all.jsonl holds every condition; day-clear + day-rain doubles the set, so half the epochs.
stage adabins-day "$epochs" --data "$world/train-all.jsonl" --conditions day-clear
stage adabins-day-rain "$((epochs / 2))" --data "$world/train-all.jsonl" --conditions day-clear,day-rain
stage md4all-ad "$epochs" --data "$world/train-all.jsonl" --conditions day-clear --translations oracle --mix 0.5
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
conds = ["day-clear", "night", "day-rain", "night-rain", "fog", "snow"]
for gt in ["lidar", "dense"]:
    print(f"\nabsRel, raw, 80 m cap, ground truth: {gt}\n")
    print("| method | " + " | ".join(conds) + " |")
    print("| --- |" + " ---: |" * len(conds))
    for m, name in [("adabins-day", "AdaBins, day-clear"), ("adabins-day-rain", "AdaBins, day-clear + day-rain"),
                    ("md4all-ad", "supervised md4all-AD (oracle rain, x = 0.5)")]:
        r = json.load(open(f"{out}/eval-{m}-{gt}.json"))["report"]["results"]["raw"]["80"]
        print(f"| {name} | " + " | ".join(f'{r[c]["metrics"]["abs_rel"]:.4f}' for c in conds) + " |")
PY
