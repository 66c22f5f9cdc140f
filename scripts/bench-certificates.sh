#!/usr/bin/env bash
# Timing certificates of every compiled task on this machine (`rafail bench`, release build):
# every instruction-set level this CPU has, on 1 and 2 threads, worst-case synthetic
# observations; writes the table into README.md between the `bench-certificates` markers and
# keeps the JSON certificates in target/bench-certificates/.
# Usage: bash scripts/bench-certificates.sh [TICKS]   (default 10000 timed ticks per case)
set -euo pipefail
cd "$(dirname "$0")/.."
TICKS="${1:-10000}"
cargo build --release --locked -p rafail-cli
BIN=target/release/rafail
OUT=target/bench-certificates
rm -rf "$OUT"
mkdir -p "$OUT"
TASKS=$("$BIN" tasks | sed -n 's/^\([a-z][a-z0-9_]*\)  (spec hash .*/\1/p')
LEVELS="portable"
grep -qw avx2 /proc/cpuinfo 2>/dev/null && grep -qw fma /proc/cpuinfo && LEVELS="$LEVELS avx2"
grep -qw avx512f /proc/cpuinfo 2>/dev/null && LEVELS="$LEVELS avx512"
for task in $TASKS; do
    for level in $LEVELS; do
        for threads in 1 2; do
            # Exit status 1 is a missed deadline, which the table reports; anything else stops.
            status=0
            "$BIN" bench --task "$task" --level "$level" --threads "$threads" --ticks "$TICKS" \
                --out "$OUT/$task-$level-$threads.json" >/dev/null || status=$?
            [ "$status" -le 1 ] || { echo "bench-certificates: $task $level $threads failed" >&2; exit 1; }
        done
    done
done
python3 - "$OUT" <<'PY'
import datetime, glob, json, os, sys
certs = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(sys.argv[1], "*.json")))]
if not certs:
    sys.exit("bench-certificates: no certificates written")
order = {"portable": 0, "avx2": 1, "avx512": 2}
certs.sort(key=lambda c: (c["task"], order[c["level"]], c["threads"]))
rows = ["| task | level | threads | p50 | p99 | p99.9 | max | deadline | margin at max | GFLOP/s at p50 | verdict |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
for c in certs:
    rows.append(
        f"| {c['task']} | {c['level']} | {c['threads']} | {c['p50_ms']:.2f} ms | {c['p99_ms']:.2f} ms "
        f"| {c['p999_ms']:.2f} ms | {c['max_ms']:.2f} ms | {c['deadline_ms']:g} ms "
        f"| {100 * c['margin_fraction']:.0f}% | {c['gflops_at_median']:.1f} | {c['verdict']} |")
cpu, ticks = certs[0]["cpu"], certs[0]["ticks"]
cores = os.cpu_count()
stamp = datetime.date.today().isoformat()
body = (f"`bash scripts/bench-certificates.sh`, {stamp}, {ticks} timed ticks per case. "
        f"Measured on: {cpu}, {cores} cores, threads unpinned.\n\n" + "\n".join(rows))
open(os.path.join(sys.argv[1], "table.md"), "w").write(body + "\n")
PY
python3 scripts/readme-block.py bench-certificates "$OUT/table.md"
