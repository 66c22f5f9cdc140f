#!/usr/bin/env bash
# Creates .venv (git-ignored) with the pinned Python packages the interoperability tests use
# (zarr and numpy write and read stores like DP3/ManiFlow tools do; onnx checks the exported
# models; eclipse-zenoh runs the alarm monitor example against the deployment node; mcap reads the
# node's recordings as Foxglove's library does).
# Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/pip install --quiet --disable-pip-version-check \
  -r crates/rafail-data/tests/python/requirements.txt \
  -r exporter/tests/python/requirements.txt \
  -r examples/zenoh/requirements.txt \
  -r crates/rafail-node/tests/python/requirements.txt
.venv/bin/python -c "import zarr, numpy, onnx, zenoh, mcap; from importlib.metadata import version; print('python test deps:', 'zarr', zarr.__version__, 'numpy', numpy.__version__, 'onnx', onnx.__version__, 'eclipse-zenoh', version('eclipse-zenoh'), 'mcap', version('mcap'))"
