#!/usr/bin/env bash
# A wall-clock run of the release binaries with faults (issue 20), for the README's figures:
#   bash scripts/fault-run.sh [MINUTES] [SEED] [WORKDIR]     (default 30 minutes, seed 7)
#
# A zenoh router on loopback (the `router` example), `rafail node` as a client of it with a
# pickplace bundle trained here, and `rafail replay` processes, one after another, each
# replaying a random rollout with `--faults` (dropped, duplicated, reordered, truncated and
# corrupted observations). Every few replays one is killed (SIGKILL) mid-episode: a publisher
# that dies; every 4.5-5.5 minutes the router is killed and restarted. At the end the node is
# stopped with SIGTERM and prints its summary and counters; the script prints what it did.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES="${1:-30}"
SEED="${2:-7}"
WORK="${3:-$(mktemp -d /tmp/rafail-fault-run.XXXXXX)}"
mkdir -p "$WORK"
ROBOT=fault-run
FAULTS="drop=0.03,duplicate=0.03,reorder=0.03,truncate=0.02,corrupt=0.01"

echo "== build (release)"
cargo build --release --locked -p rafail-cli
cargo build --release --locked -p rafail-node --example router
# Copies: a rebuild during the run must not change the binaries under test.
mkdir -p "$WORK/bin"
cp target/release/rafail target/release/examples/router "$WORK/bin/"
RAFAIL="$WORK/bin/rafail"
ROUTER="$WORK/bin/router"

if [ ! -f "$WORK/model.rfb" ]; then
    echo "== benchmark and bundle (pickplace, seed $SEED) in $WORK"
    "$RAFAIL" sim --task pickplace --demos 12 --rollouts 30 --seed "$SEED" --out "$WORK/data" --force
    "$RAFAIL" train --data "$WORK/data/demos.zarr" --out "$WORK/model.rfb" --seed "$SEED" --force
fi
ROLLOUTS="$WORK/data/rollouts.zarr"
EPISODES=30

PORT=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
ENDPOINT="tcp/127.0.0.1:$PORT"
router_pid=""
start_router() {
    "$ROUTER" "$PORT" >>"$WORK/router.log" 2>&1 &
    router_pid=$!
}
cleanup() {
    [ -n "${node_pid:-}" ] && kill "$node_pid" 2>/dev/null || true
    [ -n "$router_pid" ] && kill "$router_pid" 2>/dev/null || true
}
trap cleanup EXIT

echo "== fault run: $MINUTES min, seed $SEED, router on $ENDPOINT, faults $FAULTS"
start_router
sleep 1
"$RAFAIL" node --model "$WORK/model.rfb" --robot "$ROBOT" --mode client --connect "$ENDPOINT" \
    >"$WORK/node.log" 2>&1 &
node_pid=$!
sleep 2

RANDOM=$SEED
end=$(( $(date +%s) + MINUTES * 60 ))
next_router_restart=$(( $(date +%s) + 270 + RANDOM % 60 ))
replays=0 completed=0 failed=0 killed=0 router_restarts=0 alarms=0 episode_id=0
: >"$WORK/replays.log"
while [ "$(date +%s)" -lt "$end" ]; do
    episode=$(( RANDOM % EPISODES ))
    episode_id=$(( episode_id + 1 ))
    replays=$(( replays + 1 ))
    args=(replay --data "$ROLLOUTS" --episode "$episode" --episode-id "$episode_id" --robot "$ROBOT"
          --mode client --connect "$ENDPOINT" --faults "$FAULTS" --faults-seed "$episode_id"
          --wait-s 5)
    if [ $(( RANDOM % 8 )) -eq 0 ]; then
        # A publisher that dies mid-episode.
        timeout -s KILL "$(( 2 + RANDOM % 5 ))" "$RAFAIL" "${args[@]}" >>"$WORK/replays.log" 2>&1 || true
        killed=$(( killed + 1 ))
    elif "$RAFAIL" "${args[@]}" >>"$WORK/replays.log" 2>&1; then
        completed=$(( completed + 1 ))
    else
        failed=$(( failed + 1 ))
    fi
    if [ "$(date +%s)" -ge "$next_router_restart" ]; then
        kill -KILL "$router_pid" 2>/dev/null || true
        wait "$router_pid" 2>/dev/null || true
        sleep 1
        start_router
        router_restarts=$(( router_restarts + 1 ))
        next_router_restart=$(( $(date +%s) + 270 + RANDOM % 60 ))
        sleep 3
    fi
done
alarms=$(grep -c "FAILURE at step" "$WORK/replays.log" || true)
kill -TERM "$node_pid"
wait "$node_pid" || true
node_pid=""
echo "== replays: $replays ($completed completed, $failed failed, $killed killed mid-episode), $alarms alarms reported, $router_restarts router restarts"
echo "== injected (completed replays): $(grep '^injected:' "$WORK/replays.log" | awk '{d+=$2; u+=$4; r+=$6; t+=$8; c+=$10} END {printf "%d dropped, %d duplicated, %d reordered, %d truncated, %d corrupted", d, u, r, t, c}')"
echo "== node (the last lines of $WORK/node.log)"
tail -n 3 "$WORK/node.log"
echo "== logs in $WORK"
