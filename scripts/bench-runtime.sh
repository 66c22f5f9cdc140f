#!/usr/bin/env bash
# Runs the runtime benches (benches/runtime.rs: ticks, the encoder at every level, the sgemm
# yardstick, the naive reference; one thread) and writes their table into README.md between
# the `runtime-bench` markers. Extra arguments go to the bench (criterion filters, times).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bench-readme.sh runtime runtime-bench bench-runtime.sh "$@"
