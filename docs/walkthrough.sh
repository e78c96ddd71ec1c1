#!/usr/bin/env bash
# Records a session with the HTTP service: starts a fresh server (a free port, a throw-away
# data directory), runs each command below, and prints it with its output. docs/walkthrough.txt
# is this script's output:
#   docs/walkthrough.sh [BIN] > docs/walkthrough.txt
# Needs curl and jq. Timings and ids differ from run to run; the plans (seeded) do not.
set -euo pipefail
bin=$(realpath "${1:-target/release/ablation-planner}")
work=$(mktemp -d)
"$bin" serve --bind 127.0.0.1:0 --data-dir "$work/data" --workers 2 >"$work/out" 2>"$work/log" &
pid=$!
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -rf "$work"' EXIT
addr=""
for _ in $(seq 100); do
  addr=$(sed -n 's/^listening on //p' "$work/out")
  [ -n "$addr" ] && break
  sleep 0.1
done
[ -n "$addr" ] || { echo "the server did not start:" >&2; cat "$work/log" >&2; exit 1; }
cd "$work"
API=http://$addr
H='content-type: application/json'
echo "# A fresh server: ablation-planner serve --bind 127.0.0.1:0 --data-dir DIR --workers 2"
echo "# API=$API   H='$H'"
# Prints a command, then runs it.
step() {
  printf '\n$ %s\n' "$1"
  eval "$1"
}

echo
echo "## 1. Submit the square well: 202 Accepted, Location: /v1/jobs/{id}"
step "curl -s \$API/v1/jobs -H \"\$H\" -H 'Idempotency-Key: walkthrough-1' -D headers.txt -o job.json \\
  -d '{\"scenario\": \"square-well\", \"planner\": {\"kind\": \"graph-search\", \"k_f\": 20000, \"max_rounds\": 10}, \"seed\": 1}'"
step "grep -iE '^(HTTP|location)' headers.txt"
step "jq -c '{id, state}' job.json"
step 'JOB=$(jq -r .id job.json)'

echo
echo "## 2. Poll it until it has finished"
step 'while :; do
  J=$(curl -s $API/v1/jobs/$JOB)
  echo "$J" | jq -c "{state, progress: {round: .progress.round, cuts: .progress.cuts}}"
  case $(echo "$J" | jq -r .state) in succeeded|failed|cancelled) break;; esac
  sleep 1
done'

echo
echo "## 3. The plan"
step "curl -s \$API/v1/jobs/\$JOB/result \\
  | jq -c '{cuts: (.cuts | length), first_cut: .cuts[0], mse: .metrics.mse,
            violating_points: .metrics.violating_points, remaining_pct: .metrics.remaining_pct}'"

echo
echo "## 4. Its events: a finished job sends one state event, then the stream ends"
step 'curl -sN $API/v1/jobs/$JOB/events | cut -c1-120'

echo
echo "## 5. Cancel a long job: it stops within a second and keeps its best plan so far"
step "BIG=\$(curl -s \$API/v1/jobs -H \"\$H\" \\
  -d '{\"scenario\": \"sawtooth\", \"planner\": {\"kind\": \"graph-search\", \"k_f\": 2000000, \"max_rounds\": 500}}' | jq -r .id)"
step 'sleep 2; curl -s -X DELETE $API/v1/jobs/$BIG -o cancel.json -w "DELETE: HTTP %{http_code}\n"'
step 'until [ "$(curl -s $API/v1/jobs/$BIG | jq -r .state)" = cancelled ]; do sleep 0.5; done'
step "curl -s \$API/v1/jobs/\$BIG/result | jq -c '{cuts: (.cuts | length), stop_reason: .stats.stop_reason}'"

echo
echo "## 6. A feedback session: execute each next cut (the simulator stands in for the robot"
echo "##    and its sensor), post the measured surface, get the next cut, until done"
step "S=\$(curl -s \$API/v1/sessions -H \"\$H\" \\
  -d '{\"scenario\": \"square-well\", \"planner\": {\"kind\": \"graph-search\", \"k_f\": 5000, \"max_cuts\": 6}, \"seed\": 1}')"
step 'SID=$(echo "$S" | jq -r .id); echo "$S" | jq -c "{state, next_cut, initial_cost: .initial_metrics.cost}"'
step 'CUTS="[$(echo "$S" | jq -c .next_cut)]"
while :; do
  PTS=$(curl -s $API/v1/simulate -H "$H" -d "{\"scenario\": \"square-well\", \"cuts\": $CUTS}" | jq -c .points)
  STEP=$(curl -s $API/v1/sessions/$SID/observations -H "$H" -d "{\"points\": $PTS}")
  echo "$STEP" | jq -c "{step, cost: .metrics.cost, done, reason}"
  [ "$(echo "$STEP" | jq .done)" = true ] && break
  CUTS=$(echo "$CUTS" | jq -c --argjson c "$(echo "$STEP" | jq -c .next_cut)" ". + [\$c]")
done'
step "curl -s \$API/v1/sessions/\$SID | jq -c '{state, reason, cuts_done}'"
step "curl -s \"\$API/v1/sessions/\$SID/steps?limit=3\" | jq -c '{steps: [.items[].step], next}'"

echo
echo "## 7. The same on the built-in plant (beta and phi 5 % low, sensor noise): /advance"
step "P=\$(curl -s \$API/v1/sessions -H \"\$H\" -d '{\"scenario\": \"square-well\", \"planner\": {\"kind\": \"graph-search\", \"k_f\": 5000, \"max_cuts\": 4},
      \"plant\": {\"beta\": 2.845, \"phi\": 1.842, \"noise_std\": 0.01}}' | jq -r .id)"
step 'for i in 1 2 3 4; do curl -s -X POST $API/v1/sessions/$P/advance | jq -c "{step, cost: .metrics.cost, done, reason}"; done'

echo
echo "## 8. Bad input: problem+json naming the field"
step "curl -s \$API/v1/jobs -H \"\$H\" -d '{\"scenario\": \"square-well\", \"planner\": {\"kind\": \"graph-search\", \"k_f\": 0}}' | jq -c ."

echo
echo "## 9. Metrics"
step "curl -s \$API/metrics | grep -E '^ablation_(jobs|queue_depth)'"
