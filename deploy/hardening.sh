#!/usr/bin/env bash
# Shows the hardening rules (deadline, work limit, retention, keys and scopes, rate limit,
# 413, step paging, headers, audit) against the release binary, one curl each. Needs jq.
# Usage: deploy/hardening.sh [BIN]
set -u
bin=${1:-target/release/ablation-planner}
w=$(mktemp -d)
h() { printf %s "$1" | sha256sum | cut -d' ' -f1; }
cat > "$w/keys" <<K
# name:scope:sha256
reader:read:$(h read-key)
robot:submit:$(h submit-key)
ops:admin:$(h admin-key)
K
"$bin" serve --bind 127.0.0.1:0 --data-dir "$w/data" --workers 2 --api-keys-file "$w/keys" \
  --rate-limit 20 --retention-s 4 --max-job-s 900 --body-limit 1MiB >"$w/out" 2>"$w/log" &
pid=$!
for _ in $(seq 100); do a=$(sed -n 's/^listening on //p' "$w/out"); [ -n "$a" ] && break; sleep 0.1; done
U="http://$a"; J='content-type: application/json'
R='authorization: Bearer read-key'; S='authorization: Bearer submit-key'; A='authorization: Bearer admin-key'
echo "== 1 deadline: deadline_s 1 on a big search"
id=$(curl -s -H "$S" -H "$J" -d '{"scenario":"two-cut","planner":{"kind":"graph-search","k_f":2000000,"max_rounds":50},"deadline_s":1}' $U/v1/jobs | jq -r .id)
sleep 3; curl -s -H "$R" $U/v1/jobs/$id | jq -c "{state, submitted_by}"
curl -s -H "$R" $U/v1/jobs/$id/result | jq -c '{stats}'
echo "== 2 work limit: tumor-3d search alone, k_f 5e6"
curl -s -H "$S" -H "$J" -d '{"scenario":"tumor-3d","planner":{"kind":"graph-search","k_f":5000000,"debulk":"none"}}' $U/v1/jobs -w ' HTTP %{http_code}\n' | cut -c1-400
echo "== 3 retention 4 s: a finished job, then 404"
id2=$(curl -s -H "$S" -H "$J" -d '{"scenario":"two-cut","planner":{"kind":"nonlinear-opt"}}' $U/v1/jobs | jq -r .id)
until [ "$(curl -s -H "$R" $U/v1/jobs/$id2 | jq -r .state)" = succeeded ]; do sleep 0.2; done
curl -s -o /dev/null -w "when it finished: %{http_code}\n" -H "$R" $U/v1/jobs/$id2
sleep 7; curl -s -o /dev/null -w "7 s later: %{http_code}\n" -H "$R" $U/v1/jobs/$id2
curl -s -H "$R" $U/metrics | grep retention_deleted
echo "== 4 keys and scopes"
curl -s -o /dev/null -w "no key: %{http_code}\n" $U/v1/jobs
curl -s -o /dev/null -w "read key POST: %{http_code}\n" -H "$R" -H "$J" -d '{"scenario":"two-cut"}' $U/v1/jobs
curl -s -o /dev/null -w "submit key GET /v1/audit: %{http_code}\n" -H "$S" $U/v1/audit
curl -s -H "$R" "$U/v1/jobs/$id" | jq -c '{id, submitted_by}'
echo "== 5 rate limit 20/s: 25 GETs at once"
seq 40 | xargs -P 20 -I{} curl -s -o /dev/null -w "%{http_code}\n" -H "$R" $U/v1/scenarios | sort | uniq -c
curl -s -D - -o /dev/null -H "$R" $U/v1/scenarios | grep -i -E "^HTTP|retry-after"
sleep 2
echo "== 6 413: 20 bodies of 6 MiB over a 1 MiB limit"
head -c 6291456 /dev/zero | tr '\0' 'a' > "$w/big"
for i in $(seq 20); do curl -s -o /dev/null -w "%{http_code} " -H "$S" -H "$J" --data-binary @"$w/big" $U/v1/jobs; done; echo
echo "== 7 session step paging"
sid=$(curl -s -H "$S" -H "$J" -d '{"scenario":"two-cut","planner":{"kind":"nonlinear-opt","max_cuts":5},"plant":{"beta":2.995,"phi":1.939},"identify":true}' $U/v1/sessions | jq -r .id)
for i in 1 2 3; do curl -s -o /dev/null -H "$S" -X POST $U/v1/sessions/$sid/advance; done
curl -s -H "$R" $U/v1/sessions/$sid | jq -c '{steps_total, last_step: .last_step.step, steps: .links.steps, identification: (.identification|{beta,phi})}'
curl -s -H "$R" "$U/v1/sessions/$sid/steps?limit=2" | jq -c '{items: [.items[].step], next}'
echo "== 8 headers"
curl -s -D - -o /dev/null $U/ | grep -i -E "content-security|nosniff|referrer|frame"
curl -s -D - -o /dev/null -H "$R" $U/v1/jobs | grep -i -E "cache-control|nosniff"
echo "== 10 audit (admin), 3 a page"
curl -s -H "$A" "$U/v1/audit?limit=3" | jq -c '.entries[] | {actor, action, target, status}'
curl -s -H "$A" "$U/v1/audit?limit=3" | jq -r .next
kill $pid; wait $pid 2>/dev/null; rm -rf "$w"
