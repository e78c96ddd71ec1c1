#!/usr/bin/env bash
# Load figures of one instance, against 127.0.0.1 only and bounded in time:
#   1. submit throughput: POST /v1/jobs (202, committed) with no workers, 4000 requests;
#   2. status latency: GET /v1/jobs/{id} at 1,000 req/s for 10 s while every worker plans;
#   3. status latency: GET /v1/jobs/{id} at 3,000 req/s (20 connections x 150 req/s) for
#      10 s while both workers plan tumor-3d (the search alone, so that they plan throughout).
#   cpu (not run by default): GET /v1/jobs/{id} at 3,000 req/s with no worker, for the
#      serving cost alone.
# The status phases also print the CPU time the server's tokio threads spent per request,
# and how long they waited runnable for a core per request.
# Usage: deploy/load.sh [BIN] [postgres://... | sqlite] [submit,status,status3d,cpu]
# The serve flags' environment variables (ABLATION_PLANNER_SCHED, ABLATION_PLANNER_NICE, ...)
# reach the server; deploy/ab.sh alternates binaries or settings for a fair comparison.
# (needs `hey`: apt-get install hey). With a postgres:// URL the script makes and drops a
# database of its own on that server. Each figure is printed with the machine's load
# (uptime) beside it: on a shared machine, repeat when the load is low.
set -euo pipefail
bin=${1:-${CARGO_TARGET_DIR:-target}/release/ablation-planner}
store=${2:-sqlite}
phases=${3:-submit,status,status3d}
work=$(mktemp -d)
db=""
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done
  if [ -n "$db" ]; then psql -q "$store" -c "DROP DATABASE IF EXISTS $db WITH (FORCE)" >/dev/null || true; fi
  rm -rf "$work"
}
trap cleanup EXIT
args=()
if [ "$store" != sqlite ]; then
  db="ablation_load_$$"
  psql -q "$store" -c "CREATE DATABASE $db" >/dev/null
  args=(--database-url "${store%/*}/$db")
fi

start() { # start WORKERS NAME -> sets addr
  "$bin" serve --bind 127.0.0.1:0 --data-dir "$work/$2" --workers "$1" --queue-capacity 100000 \
    "${args[@]}" >"$work/$2.out" 2>"$work/$2.log" &
  pids+=($!)
  addr=""
  for _ in $(seq 100); do
    addr=$(sed -n 's/^listening on //p' "$work/$2.out" 2>/dev/null || true)
    [ -n "$addr" ] && break
    sleep 0.1
  done
  [ -n "$addr" ] || { cat "$work/$2.log"; exit 1; }
}
small='{"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 2000, "max_rounds": 3}}'
slow='{"scenario": "square-well", "planner": {"kind": "graph-search", "k_f": 5000000, "max_rounds": 500}}'
tumor='{"scenario": "tumor-3d", "planner": {"kind": "graph-search"}}'
has() { [[ ",$phases," == *",$1,"* ]]; }
load() { echo "   load: $(uptime | sed 's/.*load average/load average/')"; }
# submit BODY -> sets id
submit() {
  id=$(curl -s "http://$addr/v1/jobs" -H 'content-type: application/json' -d "$1" \
        | sed -n 's/.*"id":"\([^"]*\)".*/\1/p')
  [ -n "$id" ] || { echo "submission failed"; exit 1; }
}
# Field F of /proc/PID/task/*/schedstat summed over the server's tokio threads (the
# runtime's workers and its blocking pool): 1, the CPU time (ns) they have used so far
# (what serving costs, apart from the planner threads); 2, the time (ns) they have waited
# runnable for a core (what the planner threads and everything else cost them).
runtime_ns() {
  local pid=${pids[-1]} f=${1:-1} sum=0 t
  for t in /proc/"$pid"/task/*; do
    case "$(cat "$t/comm" 2>/dev/null)" in
      tokio-*) sum=$((sum + $(cut -d' ' -f"$f" "$t/schedstat" 2>/dev/null || echo 0))) ;;
    esac
  done
  echo "$sum"
}
# status RATE_PER_CONNECTION CONNECTIONS
status() {
  load
  local cpu0 wait0 out n
  cpu0=$(runtime_ns 1)
  wait0=$(runtime_ns 2)
  out=$(hey -z 10s -c "$2" -q "$1" -t 10 "http://$addr/v1/jobs/$id")
  echo "$out" | grep -E "Requests/sec|50% in|90% in|99% in|responses|Error"
  n=$(echo "$out" | sed -n 's/.*\[200\][[:space:]]*\([0-9]*\) responses.*/\1/p')
  [ -n "$n" ] && [ "$n" -gt 0 ] &&
    echo "   runtime CPU per request: $(( ($(runtime_ns 1) - cpu0) / n / 1000 )) us, waiting for a core: $(( ($(runtime_ns 2) - wait0) / n / 1000 )) us ($n answered 200)"
  load
  curl -s "http://$addr/readyz"; echo
}

if has submit; then
  echo "== submit throughput ($store), one instance, no workers"
  start 0 submit
  load
  hey -n 4000 -c 32 -t 10 -m POST -T application/json -d "$small" "http://$addr/v1/jobs" \
    | grep -E "Requests/sec|99% in|responses"
  kill "${pids[-1]}"; wait "${pids[-1]}" 2>/dev/null || true
fi

if has status; then
  echo "== status p99 ($store): 1,000 req/s for 10 s while every worker plans"
  start 2 status
  for _ in 1 2 3; do submit "$slow"; done
  sleep 2
  curl -s "http://$addr/readyz"; echo
  status 50 20
  kill "${pids[-1]}"; wait "${pids[-1]}" 2>/dev/null || true
fi

if has cpu; then
  echo "== status cost ($store): 3,000 req/s for 10 s, no worker (the serving work alone)"
  start 0 cpu
  submit "$small"
  status 150 20
  kill "${pids[-1]}"; wait "${pids[-1]}" 2>/dev/null || true
fi

if has status3d; then
  echo "== status p99 ($store): 3,000 req/s for 10 s while both workers plan tumor-3d"
  start 2 status3d
  for _ in 1 2; do submit "$tumor"; done
  sleep 3
  curl -s "http://$addr/readyz"; echo
  status 150 20
  kill "${pids[-1]}"; wait "${pids[-1]}" 2>/dev/null || true
fi
