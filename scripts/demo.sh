#!/usr/bin/env bash
# The README's main command (`make demo`): the whole md4all pipeline on the demo synthetic world,
# as pipelines/demo.toml describes it — world → ForkGAN day→night and day→rain → the translated
# training set → baseline, md4all-AD, md4all-DD → evaluation per condition → the tables
# (demo/results.md) and the picture (demo/comparison.png). Every stage skips finished work; a
# killed run resumes where it stopped. THREADS=N (`make demo THREADS=N`) runs every stage with
# N libtorch threads (`md4all pipeline --threads N`).
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${CARGO_TARGET_DIR:-target}/release"  # the Makefile builds the cu130 variant in target/cu130
"$bin/md4all-depth" info
exec "$bin/md4all" pipeline ${THREADS:+--threads "$THREADS"} "${1:-pipelines/demo.toml}"
