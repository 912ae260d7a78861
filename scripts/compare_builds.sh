#!/usr/bin/env bash
# Compares two builds of the toolkit on short training runs, for changes that must not move a
# number (refactors): scripts/compare_builds.sh OLD_BIN_DIR NEW_BIN_DIR [WORK_DIR]
#
# Each build trains, in the same folder one after the other, 4 steps of every depth method
# (baseline, md4all-AD on the oracle translations plus a 2-step resume, md4all-DD from that
# baseline, supervised AdaBins) and 4 + 2 resumed steps of a tiny ForkGAN, on the tiny synthetic
# world; then the final checkpoints' SHA-256 and the metrics (wall time left out) are compared.
# Checkpoints are byte-deterministic (docs/design/toolkit.md §3), so equal runs hash equal; a
# checkpoint also stores its config text, so a change of the config's layout alone changes its
# hash while its metrics stay equal.
set -euo pipefail
old=$1 new=$2 work=${3:-$(mktemp -d)}
export OMP_NUM_THREADS=1
world=$work/world
[ -f "$world/train.jsonl" ] || "$old/md4all-data" synth --preset tiny --out "$world" >/dev/null 2>&1
summary() {
  local bin=$1 out=$work/runs
  rm -rf "$out"
  "$bin/md4all-depth" train --method baseline --preset tiny --data "$world/train.jsonl" --max-steps 4 --run "$out/base" >/dev/null 2>&1
  "$bin/md4all-depth" train --method ad --preset tiny --data "$world/train.jsonl" --translations oracle --max-steps 4 --run "$out/ad" >/dev/null 2>&1
  "$bin/md4all-depth" train --run "$out/ad" --resume --max-steps 6 >/dev/null 2>&1
  "$bin/md4all-depth" train --method dd --preset tiny --data "$world/train.jsonl" --translations oracle --teacher "$out/base" --max-steps 4 --run "$out/dd" >/dev/null 2>&1
  "$bin/md4all-depth" train --method supervised --preset tiny --data "$world/train-all.jsonl" --conditions day-clear,day-rain --max-steps 4 --run "$out/sup" >/dev/null 2>&1
  "$bin/forkgan" train --preset tiny --data "day=$world/train.jsonl,night=$world/gan-night.jsonl" --max-steps 4 --run "$out/gan" >/dev/null 2>&1
  "$bin/forkgan" train --run "$out/gan" --resume --max-steps 6 >/dev/null 2>&1
  for r in base ad dd sup gan; do
    local ck
    ck=$(ls "$out/$r/checkpoints" | tail -1)
    printf '%s %s checkpoint=%s metrics=%s\n' "$r" "$ck" "$(sha256sum "$out/$r/checkpoints/$ck" | cut -c1-16)" \
      "$(python3 -c "import json,sys; [print(sorted((k, v) for k, v in json.loads(l).items() if k != 'wall_time')) for l in open(sys.argv[1])]" "$out/$r/metrics.jsonl" | sha256sum | cut -c1-16)"
  done
}
summary "$old" > "$work/old.txt"
summary "$new" > "$work/new.txt"
paste -d'\n' "$work/old.txt" "$work/new.txt" | sed 'N;s/\n/  |  /'
if diff -q "$work/old.txt" "$work/new.txt" >/dev/null; then echo "identical"; else echo "differ"; exit 1; fi
