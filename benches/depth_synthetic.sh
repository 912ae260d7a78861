#!/usr/bin/env bash
# The self-supervised benchmark on the synthetic world (docs/experiments/depth-synthetic.md) (small preset, 96×320): the day-trained baseline,
# md4all-AD and md4all-DD with the world's oracle translations (night + day-rain, x = 0.66),
# each evaluated per condition on the test split. About 20 minutes on a 2-core CPU with the defaults.
#   benches/depth_synthetic.sh [OUT_DIR] [BASELINE_STEPS] [AD_STEPS] [DD_STEPS]
set -euo pipefail
out=${1:-runs/bench-depth}
base_steps=${2:-800}
ad_steps=${3:-800}
dd_steps=${4:-500}
bin=target/release/md4all-depth
world=data/synth-small
common=(--synth-preset small --preset demo --size 96x320)
mkdir -p "$out"
[ -f "$out/baseline/config.toml" ] && r=(--resume) || r=()
$bin train --method baseline "${common[@]}" --max-steps "$base_steps" --run "$out/baseline" "${r[@]}" > "$out/baseline.json"
[ -f "$out/ad/config.toml" ] && r=(--resume) || r=()
$bin train --method ad --translations oracle "${common[@]}" --max-steps "$ad_steps" --run "$out/ad" "${r[@]}" > "$out/ad.json"
[ -f "$out/dd/config.toml" ] && r=(--resume) || r=()
$bin train --method dd --translations oracle --teacher "$out/baseline" "${common[@]}" --max-steps "$dd_steps" --run "$out/dd" "${r[@]}" > "$out/dd.json"
for m in baseline ad dd; do
  $bin eval --run "$out/$m" --manifest "$world/test.jsonl" --out "$out/eval-$m" > /dev/null
done
python3 - "$out" <<'PY'
import json, sys
out = sys.argv[1]
conds = ["day-clear", "night", "day-rain", "night-rain", "fog", "snow"]
print("| method | " + " | ".join(conds) + " |")
print("| --- |" + " ---: |" * len(conds))
for m, name in [("baseline", "baseline"), ("ad", "md4all-AD (oracle)"), ("dd", "md4all-DD (oracle)")]:
    r = json.load(open(f"{out}/eval-{m}.json"))["report"]["results"]
    for mode in ["raw", "gt"]:
        cells = [f'{r[mode]["80"][c]["metrics"]["abs_rel"]:.4f}' for c in conds]
        print(f"| {name} ({mode}) | " + " | ".join(cells) + " |")
PY
