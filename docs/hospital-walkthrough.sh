#!/usr/bin/env bash
# Records the hospital integration end to end on 127.0.0.1: a real PACS (Orthanc with its
# DICOMweb plugin), a webhook receiver that checks every Standard Webhooks signature, and the
# service between them. A structure set is imported from the PACS, planned, and its RTSTRUCT
# and SEG exports stored back on the PACS (STOW-RS) while a signed webhook says the job ended;
# then the service is killed (kill -9) between a job's end and its delivery and delivers
# after the restart. Everything lives in throw-away directories and free ports, and is
# stopped on exit. docs/hospital-walkthrough.txt is this script's output:
#   docs/hospital-walkthrough.sh [BIN] > docs/hospital-walkthrough.txt
# Needs curl, jq, python3, Orthanc and its DICOMweb plugin (Debian: orthanc,
# orthanc-dicomweb) and dciodvfy (dicom3tools). Exits non-zero when a step fails. Ids, ports,
# times and signatures differ from run to run.
set -euo pipefail
bin=$(realpath "${1:-target/release/ablation-planner}")
repo=$(cd "$(dirname "$0")/.." && pwd)
fixture=$repo/tests/data/imaging/rtstruct.dcm
orthanc=${ABLATION_ORTHANC:-$(command -v Orthanc || echo /usr/sbin/Orthanc)}
plugin=${ABLATION_ORTHANC_DICOMWEB:-$(dpkg -L orthanc-dicomweb 2>/dev/null | grep -m1 '/libOrthancDicomWeb\.so' || echo /usr/share/orthanc/plugins/libOrthancDicomWeb.so)}
for need in curl jq python3 dciodvfy "$orthanc" "$plugin" "$fixture"; do
  command -v "$need" >/dev/null || [ -f "$need" ] || { echo "missing: $need" >&2; exit 1; }
done

work=$(mktemp -d)
opid="" rpid="" spid="" wpid=""
stop() { # stops a process we started (by its pid) and reaps it
  [ -n "$1" ] && { kill "$1" 2>/dev/null || true; wait "$1" 2>/dev/null || true; }
  return 0
}
cleanup() {
  rc=$?
  stop "$spid"; stop "$rpid"; stop "$opid"; stop "$wpid"
  if [ "$rc" -ne 0 ]; then
    echo "FAILED (exit $rc); the service's log:" >&2
    cat "$work"/service*.log >&2 2>/dev/null || true
  fi
  rm -rf "$work"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 124' TERM INT
# A watchdog: a step that waits longer than 4 minutes in all fails the script.
(sleep 240 & s=$!; trap 'kill $s; exit 0' TERM; wait $s; echo "timed out" >&2; kill -TERM $$) &
wpid=$!
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
# Waits up to $1 tenths of a second for the command $2 to succeed.
wait_for() {
  for _ in $(seq "$1"); do eval "$2" >/dev/null 2>&1 && return 0; sleep 0.1; done
  echo "gave up waiting for: $2" >&2
  return 1
}

# The PACS: Orthanc on a free port, DICOMweb on, no DICOM listener, no authentication.
oport=$(free_port)
mkdir -p "$work/orthanc"
jq -n --arg dir "$work/orthanc/storage" --argjson port "$oport" --arg plugin "$plugin" '{
  Name: "walkthrough-pacs", StorageDirectory: $dir, IndexDirectory: $dir, HttpPort: $port,
  HttpServerEnabled: true, DicomServerEnabled: false, RemoteAccessAllowed: true,
  AuthenticationEnabled: false, SaveJobs: false, Plugins: [$plugin],
  DicomWeb: {Enable: true, Root: "/dicom-web/"}}' >"$work/orthanc/orthanc.json"
(cd "$work/orthanc" && exec "$orthanc" orthanc.json >orthanc.log 2>&1) &
opid=$!
PACS=http://127.0.0.1:$oport
wait_for 600 "curl -sf $PACS/dicom-web/studies"

# The receiver: logs each POST's Standard Webhooks headers and whether the signature verifies
# with the secret; with --fail-first it answers the first request 503 (a retry follows).
cat >"$work/receiver.py" <<'EOF'
import base64, hashlib, hmac, json, sys, time
from http.server import BaseHTTPRequestHandler, HTTPServer

port, secret_file, log = int(sys.argv[1]), sys.argv[2], sys.argv[3]
fail_first = "--fail-first" in sys.argv
secret = open(secret_file).read().strip()
key = base64.b64decode(secret.removeprefix("whsec_"))
seen = 0

def verify(h, body):
    msg = f'{h["webhook-id"]}.{h["webhook-timestamp"]}.'.encode() + body
    want = "v1," + base64.b64encode(hmac.new(key, msg, hashlib.sha256).digest()).decode()
    fresh = abs(time.time() - int(h["webhook-timestamp"])) < 300
    return fresh and any(hmac.compare_digest(want, s) for s in h["webhook-signature"].split())

class Hook(BaseHTTPRequestHandler):
    def do_POST(self):
        global seen
        seen += 1
        body = self.rfile.read(int(self.headers.get("content-length", 0)))
        ok = verify(self.headers, body)
        status = 503 if fail_first and seen == 1 else (204 if ok else 401)
        event = json.loads(body)
        with open(log, "a") as f:
            f.write(f"POST {self.path} webhook-id: {self.headers['webhook-id']}\n"
                    f"  webhook-timestamp: {self.headers['webhook-timestamp']}\n"
                    f"  webhook-signature: {self.headers['webhook-signature']}\n"
                    f"  signature verified: {'yes' if ok else 'NO'}; type {event['type']}, "
                    f"job {event['data']['id']} {event['data']['state']}; answered {status}\n")
        self.send_response(status)
        self.send_header("content-length", "0")
        self.end_headers()

    def log_message(self, *args):
        pass

HTTPServer(("127.0.0.1", port), Hook).serve_forever()
EOF
rport=$(free_port)
echo "whsec_$(head -c 32 /dev/urandom | base64)" >"$work/webhook.secret"
start_receiver() {
  python3 "$work/receiver.py" "$rport" "$work/webhook.secret" "$work/receiver.log" "$@" &
  rpid=$!
  wait_for 100 "python3 -c 'import socket; socket.create_connection((\"127.0.0.1\", $rport))'"
}
start_receiver --fail-first

# The service, on a data directory that outlives it (the restart in step 5 reuses it).
start_service() {
  local n=$1 addr=""
  "$bin" serve --bind 127.0.0.1:0 --data-dir "$work/data" --workers 1 \
    --dicomweb-url "$PACS/dicom-web" --webhook-secret-file "$work/webhook.secret" \
    --webhook-allow "http://127.0.0.1:$rport/" >"$work/service$n.out" 2>"$work/service$n.log" &
  spid=$!
  for _ in $(seq 100); do
    addr=$(sed -n '1s/^listening on //p' "$work/service$n.out")
    [ -n "$addr" ] && break
    sleep 0.1
  done
  [ -n "$addr" ] || { echo "the service did not start" >&2; return 1; }
  API=http://$addr
}

cd "$work"
cp "$fixture" rtstruct.dcm
H='content-type: application/json'
RX=http://127.0.0.1:$rport
# Prints a command, then runs it.
step() {
  printf '\n$ %s\n' "$1"
  eval "$1"
}

echo "# A PACS: Orthanc $("$orthanc" --version | head -1 | awk '{print $NF}') with its DICOMweb plugin, storage in a temporary directory"
echo "# PACS=$PACS   (DICOMweb root \$PACS/dicom-web)"
echo "# A webhook receiver: python3 receiver.py $rport webhook.secret receiver.log --fail-first"
echo "#   RX=$RX (a python3 http.server: verifies each signature with the secret, logs the"
echo "#   headers, answers its first request 503 and the others 204)"
echo "# A secret: webhook.secret holds whsec_ and the base64 of 32 random bytes"

echo
echo "## 1. The hospital's archive holds a structure set (Orthanc's REST upload)"
step "curl -s \$PACS/instances --data-binary @rtstruct.dcm | jq -c '{Status, ParentSeries}'"
step "STUDY=\$(python3 -c 'import pydicom; print(pydicom.dcmread(\"rtstruct.dcm\").StudyInstanceUID)')"
step "SERIES=\$(python3 -c 'import pydicom; print(pydicom.dcmread(\"rtstruct.dcm\").SeriesInstanceUID)')"
step 'echo "study $STUDY, series $SERIES"'

echo
echo "## 2. The service, pointed at the PACS and allowed to call the receiver back"
start_service 1
echo
echo "\$ ablation-planner serve --bind 127.0.0.1:0 --data-dir DIR --workers 1 \\"
echo "    --dicomweb-url \$PACS/dicom-web --webhook-secret-file webhook.secret --webhook-allow \$RX/"
head -1 "$work/service1.out"
echo "# API=$API   H='$H'"

echo
echo "## 3. Import the structure set from the PACS (QIDO-RS, then WADO-RS), plan it with"
echo "##    a callback and both DICOM exports delivered to the PACS"
step 'GRID="[$(seq -s, -12 12)]"; echo "$GRID"'
step "curl -s \$API/v1/imports -H \"\$H\" -o imported.json -w 'HTTP %{http_code}\\n' -d '{
  \"dicomweb\": {\"study\": \"'\$STUDY'\", \"series\": \"'\$SERIES'\"},
  \"options\": {\"target\": \"GTV\", \"avoid\": \"Vessel\", \"grid\": {\"x\": '\$GRID', \"y\": '\$GRID'},
              \"frame\": {\"origin\": [10.0, -20.0, 41.0], \"u\": [1.0, 0.0, 0.0], \"v\": [0.0, 1.0, 0.0]}}}'"
step "jq -c '.import' imported.json | cut -c1-300"
step "JOB=\$(jq -c '{problem, planner: {kind: \"nonlinear-opt\", max_rounds: 5},
               deliver: {dicomweb: [\"rtstruct\", \"seg\"]}, callback: {url: \$hook}}' --arg hook \$RX/hook imported.json \\
  | curl -s \$API/v1/jobs -H \"\$H\" -d @- | jq -r .id); echo \$JOB"
step 'until curl -s $API/v1/jobs/$JOB | jq -e ".state != \"queued\" and .state != \"running\"
    and (.deliveries | length == 3) and all(.deliveries[]; .state != \"pending\")" >/dev/null; do sleep 0.5; done'
step "curl -s \$API/v1/jobs/\$JOB | jq -c '.state, .deliveries[]'"
jq -e 'all(.deliveries[]; .state == "delivered")' <(curl -s "$API/v1/jobs/$JOB") >/dev/null

echo
echo "## 4. What arrived. The receiver: the 503 retried once, the same webhook-id, every"
echo "##    signature verified with the secret"
step 'cat receiver.log'
grep -q 'signature verified: yes' receiver.log
! grep -q 'signature verified: NO' receiver.log
echo
echo "## The PACS (QIDO-RS): the imported RTSTRUCT and, in its study, the plan's RTSTRUCT and SEG"
step "curl -s \$PACS/dicom-web/studies/\$STUDY/series | jq -c '.[] | {modality: .\"00080060\".Value[0],
    series: .\"0020000E\".Value[0], description: .\"0008103E\".Value[0], instances: .\"00201209\".Value[0]}'"
[ "$(curl -s "$PACS/dicom-web/studies/$STUDY/series" | jq '[.[] | ."00080060".Value[0]] | sort == ["RTSTRUCT", "RTSTRUCT", "SEG"]')" = true ]
echo
echo "## The exports the service serves, checked by dciodvfy (dicom3tools)"
step 'for f in rtstruct seg; do
  curl -s $API/v1/jobs/$JOB/export.$f.dcm -o export.$f.dcm
  dciodvfy export.$f.dcm >dciodvfy.$f.txt 2>&1 || true
  echo "export.$f.dcm: $(wc -c <export.$f.dcm) bytes, $(grep -c "^Error" dciodvfy.$f.txt || true) errors, $(grep -c "^Warning" dciodvfy.$f.txt || true) warnings; the tail:"
  tail -n 4 dciodvfy.$f.txt | sed "s/^/    /"
done'
for f in rtstruct seg; do
  [ "$(grep -c '^Error' "dciodvfy.$f.txt" || true)" = 0 ] || { echo "dciodvfy found errors in export.$f.dcm" >&2; exit 1; }
done

echo
echo "## 5. kill -9 between a job's end and its delivery. The receiver stops; a job with a"
echo "##    callback succeeds and its delivery fails (no answer) and stays pending"
stop "$rpid"; rpid=""
echo
echo "\$ kill \$RECEIVER_PID"
: >receiver.log
step "JOB2=\$(jq -c '{problem, planner: {kind: \"nonlinear-opt\", max_rounds: 2}, callback: {url: \$hook}}' --arg hook \$RX/hook imported.json \\
  | curl -s \$API/v1/jobs -H \"\$H\" -d @- | jq -r .id); echo \$JOB2"
step 'until curl -s $API/v1/jobs/$JOB2 | jq -e ".deliveries[0].last_error | type == \"string\"" >/dev/null; do sleep 0.2; done'
step "curl -s \$API/v1/jobs/\$JOB2 | jq -c '.state, .deliveries[]'"
step 'HOOK=$(curl -s $API/v1/jobs/$JOB2 | jq -r ".deliveries[0].id")'
[ "$(curl -s "$API/v1/jobs/$JOB2" | jq -r '.state + " " + .deliveries[0].state')" = "succeeded pending" ]
echo
echo "\$ kill -9 \$SERVICE_PID"
kill -9 "$spid"; wait "$spid" 2>/dev/null || true; spid=""
if curl -s -o /dev/null "$API/healthz"; then echo "the service still answers" >&2; exit 1; fi
echo "# (the service is gone: $API refuses connections)"
echo
echo "## The receiver up again, the service again on the same data directory: the delivery"
echo "## arrives under the id it had before the kill"
start_receiver
echo
echo "\$ python3 receiver.py $rport webhook.secret receiver.log &   # again, on the same port, answering 204"
start_service 2
echo
echo "\$ ablation-planner serve (the same flags and data directory)"
head -1 "$work/service2.out"
echo "# API=$API"
step 'until [ -s receiver.log ]; do sleep 0.2; done; cat receiver.log'
step 'until curl -s $API/v1/jobs/$JOB2 | jq -e ".deliveries[0].state == \"delivered\"" >/dev/null; do sleep 0.2; done'
step "curl -s \$API/v1/jobs/\$JOB2 | jq -c '.state, .deliveries[]'"
step "grep -q \"webhook-id: \$HOOK\" receiver.log && echo \"the same webhook-id: \$HOOK\""
grep -q 'signature verified: yes' receiver.log

echo
echo "## Done: the receiver, the service and the PACS are stopped, the directories removed"
