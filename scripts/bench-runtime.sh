#!/usr/bin/env bash
# Runs the runtime benches (benches/runtime.rs: ticks, the encoder at every level, the sgemm
# yardstick, the naive reference; one thread) and writes their table into README.md between
# the `runtime-bench` markers. Extra arguments go to the bench (criterion filters, times).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo bench --locked --bench runtime -- "$@"
TABLE=target/runtime-bench.md
[ -f "$TABLE" ] || { echo "bench-runtime: $TABLE was not written" >&2; exit 1; }
BODY=target/runtime-bench-block.md
printf '`bash scripts/bench-runtime.sh`, %s. %s\n' "$(date +%F)" "$(cat "$TABLE")" > "$BODY"
python3 scripts/readme-block.py runtime-bench "$BODY"
