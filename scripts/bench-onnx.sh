#!/usr/bin/env bash
# Runs the native-vs-onnxruntime benches (benches/onnx.rs, one thread each) and writes their
# table into README.md between the `onnx-bench` markers. Fetches onnxruntime first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-onnxruntime.sh
bash scripts/bench-readme.sh onnx onnx-bench bench-onnx.sh "$@"
