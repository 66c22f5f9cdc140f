#!/usr/bin/env bash
# Runs one criterion bench that writes its markdown table to target/<MARKER>.md and puts that
# table, after a dated line naming SCRIPT, into README.md between the `<MARKER>` markers.
# Shared by bench-runtime.sh and bench-onnx.sh.
# Usage: bash scripts/bench-readme.sh BENCH MARKER SCRIPT [bench arguments...]
set -euo pipefail
cd "$(dirname "$0")/.."
BENCH="$1" MARKER="$2" SCRIPT="$3"
shift 3
cargo bench --locked --bench "$BENCH" -- "$@"
TABLE="target/$MARKER.md"
[ -f "$TABLE" ] || { echo "$SCRIPT: $TABLE was not written" >&2; exit 1; }
BODY="target/$MARKER-block.md"
printf '`bash scripts/%s`, %s. %s\n' "$SCRIPT" "$(date +%F)" "$(cat "$TABLE")" > "$BODY"
python3 scripts/readme-block.py "$MARKER" "$BODY"
