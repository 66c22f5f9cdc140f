#!/usr/bin/env bash
# Runs the native-vs-onnxruntime benches (benches/onnx.rs, one thread each) and writes their
# table into README.md between the `onnx-bench` markers. Fetches onnxruntime first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-onnxruntime.sh
cargo bench --locked --bench onnx -- "$@"
TABLE=target/onnx-bench.md
[ -f "$TABLE" ] || { echo "bench-onnx: $TABLE was not written" >&2; exit 1; }
python3 - "$TABLE" <<'PY'
import sys, datetime
table = open(sys.argv[1]).read().strip()
start, end = "<!-- onnx-bench:start -->", "<!-- onnx-bench:end -->"
readme = open("README.md").read()
if start not in readme or end not in readme:
    sys.exit("bench-onnx: README.md has no onnx-bench markers")
head, rest = readme.split(start, 1)
_, tail = rest.split(end, 1)
stamp = datetime.date.today().isoformat()
body = f"{start}\n`bash scripts/bench-onnx.sh`, {stamp}. {table}\n{end}"
open("README.md", "w").write(head + body + tail)
print("README.md: onnx bench table updated")
PY
