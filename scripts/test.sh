#!/usr/bin/env bash
# Every test of the workspace, as CI runs them. With cargo-nextest (on the CI machines) the test
# binaries run side by side, so the long end-to-end tests of different crates (training, the demo,
# the efficacy test) overlap on two cores instead of running one binary after another; nextest
# does not run doctests, so they follow. Without nextest: plain `cargo test`, the same tests.
set -euo pipefail
cd "$(dirname "$0")/.."
# The tests that train allocate and free tensors of megabytes each step; glibc's defaults return
# that memory to the kernel and fault it back in (a sixth of a training's time). The `rafail`
# binary sets the same policy itself (crates/rafail-cli/src/memory.rs); the test binaries get it
# here. Results do not change, only system time.
export GLIBC_TUNABLES="${GLIBC_TUNABLES:-glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824}"
# nextest >= 0.9.91 reads the test priorities in .config/nextest.toml (slowest tests first).
nextest_ok() {
    local version
    version=$(cargo nextest --version 2>/dev/null | sed -n 's/^cargo-nextest \([0-9.]*\).*/\1/p' | head -1)
    [ -n "$version" ] && [ "$(printf '%s\n0.9.91\n' "$version" | sort -V | head -1)" = "0.9.91" ]
}
if command -v cargo-nextest >/dev/null 2>&1 && nextest_ok; then
    cargo nextest run --workspace --locked --no-fail-fast "$@"
    cargo test --workspace --doc --locked
else
    cargo test --workspace --locked "$@"
fi
