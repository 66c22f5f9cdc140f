#!/usr/bin/env bash
# Everything the tests need beyond the Rust toolchain, idempotent: the Python test packages in
# `.venv`, onnxruntime's shared library in `.onnxruntime/` (both git-ignored), and Chromium with
# playwright-core for the live-page test.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup-python.sh
bash scripts/setup-onnxruntime.sh
bash scripts/setup-browser.sh
