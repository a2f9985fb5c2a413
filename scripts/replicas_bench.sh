#!/usr/bin/env bash
# Two replicas sharing one Redis against one replica alone, same total workers, cached template:
# runs scripts/load_test.py against each configuration in turn (interleaved, ROUNDS times, since
# a busy machine drifts), in both modes (synchronous /v1/match and queued /v1/jobs). Prints one
# JSON line per run, prefixed with its configuration; after a jobs run, the exact per-job state time
# (submission plus run, joined from the replicas' logs). ROUNDS, RUN_S, MODES ("match jobs"),
# CONFIGS ("memory redis-1x2 redis-2x1") and CONCURRENCY choose what runs.
#
#   cargo build --release && scripts/replicas_bench.sh
#
# Configurations: `memory` (one replica, --workers 2, no Redis), `redis-1x2` (one replica,
# --workers 2, Redis), `redis-2x1` (two replicas, --workers 1 each, one Redis). Starts its own
# redis-server (append-only file) on a free loopback port in a temporary directory.
set -euo pipefail
BIN=${BIN:-target/release/pdcmatch}
RUN_S=${RUN_S:-40}
ROUNDS=${ROUNDS:-2}
CONCURRENCY=${CONCURRENCY:-2}
DATA=${DATA:-../shared/data/FAUST_r/off}
METHOD=${METHOD:-learned}
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
DIR=$(mktemp -d)
redis-server --port "$PORT" --bind 127.0.0.1 --save "" --appendonly yes --appendfsync everysec \
    --dir "$DIR" >/dev/null &
REDIS_PID=$!
cleanup() {
    for f in "$DIR"/*.pid; do [[ -e $f ]] && kill "$(cat "$f")" 2>/dev/null || true; done
    kill "$REDIS_PID" 2>/dev/null || true
    rm -rf "$DIR"
}
trap cleanup EXIT
until redis-cli -p "$PORT" ping >/dev/null 2>&1; do sleep 0.1; done

# start NAME WORKERS [redis]: prints the replica's URL once it is ready.
start() {
    local redis=()
    [[ ${3:-} == redis ]] && redis=(--redis-url "redis://127.0.0.1:$PORT/0")
    "$BIN" serve --bind 127.0.0.1:0 --method "$METHOD" --workers "$2" --threads-per-worker 1 \
        "${redis[@]}" >"$DIR/$1.out" 2>"$DIR/$1.err" &
    echo $! >"$DIR/$1.pid"
    until grep -q listening "$DIR/$1.out" 2>/dev/null; do sleep 0.1; done
    local url
    url=$(sed -n 's/pdcmatch listening on //p' "$DIR/$1.out")
    until curl -sf "$url/health/ready" >/dev/null; do sleep 0.2; done
    echo "$url"
}

stop_all() {
    for f in "$DIR"/*.pid; do
        [[ -e $f ]] || continue
        local p
        p=$(cat "$f")
        kill "$p" 2>/dev/null || true
        while kill -0 "$p" 2>/dev/null; do sleep 0.1; done
        rm -f "$f"
    done
    rm -f "$DIR"/*.err "$DIR"/*.out
    redis-cli -p "$PORT" flushall >/dev/null
}

run() { # LABEL MODE BASE...
    local label=$1 mode=$2
    shift 2
    local bases=()
    for b in "$@"; do bases+=(--base "$b"); done
    local flag=()
    [[ $mode == jobs ]] && flag=(--jobs)
    echo -n "$label $mode "
    python3 scripts/load_test.py "${bases[@]}" "${flag[@]}" --template "$DATA/tr_reg_080.off" \
        --scans "$DATA"/tr_reg_08[1-9].off --seconds "$RUN_S" --concurrency "$CONCURRENCY"
    if [[ $mode == jobs ]]; then job_state_time; fi
}

# One queued job's whole state time, exactly: its submission's and its run's summed Redis calls,
# joined by job id from the replicas' `job queued` and `job run ended` log lines.
job_state_time() {
    cat "$DIR"/*.err | python3 -c '
import json, statistics, sys
queued, run = {}, {}
for line in sys.stdin:
    try:
        f = json.loads(line)["fields"]
    except (ValueError, KeyError):
        continue
    if f.get("message") == "job queued" and f.get("new"):
        queued[f["job"]] = f["state_ms"]
    elif f.get("message") == "job run ended":
        run[f["job"]] = run.get(f["job"], 0.0) + f["state_ms"]
both = sorted(queued[j] + run[j] for j in queued if j in run)
if len(both) >= 2:
    q = statistics.quantiles(both, n=100, method="inclusive")
    print("  per job state ms:", json.dumps({"jobs": len(both), "mean": round(statistics.mean(both), 2),
          "p50": round(q[49], 2), "p99": round(q[98], 2),
          "largest": [round(x, 2) for x in both[:-6:-1]]}))
'
}

for round in $(seq "$ROUNDS"); do
    for mode in ${MODES:-match jobs}; do
        for config in ${CONFIGS:-memory redis-1x2 redis-2x1}; do
            case $config in
                memory) a=$(start a 2); run memory "$mode" "$a" ;;
                redis-1x2) a=$(start a 2 redis); run redis-1x2 "$mode" "$a" ;;
                redis-2x1) a=$(start a 1 redis); b=$(start b 1 redis); run redis-2x1 "$mode" "$a" "$b" ;;
            esac
            stop_all
        done
    done
done
