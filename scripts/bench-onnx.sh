#!/usr/bin/env bash
# Runs the native-vs-onnxruntime benches (benches/onnx.rs, one thread each) and writes their
# table into README.md between the `onnx-bench` markers. Fetches onnxruntime first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-onnxruntime.sh
cargo bench --locked --bench onnx -- "$@"
TABLE=target/onnx-bench.md
[ -f "$TABLE" ] || { echo "bench-onnx: $TABLE was not written" >&2; exit 1; }
# The README block: a dated line, then the table the bench wrote.
BODY=target/onnx-bench-block.md
printf '`bash scripts/bench-onnx.sh`, %s. %s\n' "$(date +%F)" "$(cat "$TABLE")" > "$BODY"
python3 scripts/readme-block.py onnx-bench "$BODY"
