#!/usr/bin/env bash
# Builds the Dockerfile with podman, runs the image, waits for /healthz, plans one job
# through it and cleans up. Made for a machine that reaches Debian's mirror and crates.io
# but no image registry:
#   - debian:bookworm-slim is made locally (debootstrap, imported and tagged under the
#     name the Dockerfile's FROM uses);
#   - rust:1-bookworm likewise: that Debian with gcc and this machine's own Rust toolchain
#     (`rustc --print sysroot`) copied in;
#   - podman runs with runc (crun fails on some cgroup layouts) and explicit ulimits.
# Both base images stay in podman's store, so a second run skips them; the build layers
# are cached as well (only the crate itself rebuilds when src/ changes).
# Usage: deploy/container-check.sh        (as root, or with sudo for apt-get/debootstrap)
# Time on a fresh machine (measured on the project's 2 shared cores at load 22-25, so a quiet
# machine takes a fraction): debootstrap 3 min, import 1 min, the rust base image 7 min
# (copying the toolchain), the podman build 52 min (dependencies 31 min, the crate 15 min),
# running and planning through the container a few seconds.
# Environment: CONTAINER_CHECK_WORK (default /var/tmp/ablation-container-check) keeps the
# rootfs and the toolchain copy; CONTAINER_CHECK_PORT (default: a free port) the host port;
# CONTAINER_CHECK_KEEP=1 keeps the image afterwards.
set -euo pipefail
cd "$(dirname "$0")/.."

work=${CONTAINER_CHECK_WORK:-/var/tmp/ablation-container-check}
image=localhost/ablation-planner:check
name=ablation-planner-check-$$
start_all=$(date +%s)
stage_start=$start_all
stage() {
  local now
  now=$(date +%s)
  [ -n "${stage_name:-}" ] && printf '==> %s: done in %ds\n' "$stage_name" $((now - stage_start))
  stage_name=$1 stage_start=$now
  printf '\n==> [%s] %s\n' "$(date -u +%T)" "$1"
}
fail() {
  printf '\nFAILED (%s): %s\n' "${stage_name:-setup}" "$*" >&2
  exit 1
}
# The runtime and limits podman needs on hosts like ours; CONTAINERS_CONF keeps them out
# of the global configuration.
export CONTAINERS_CONF="$work/containers.conf"
run_flags=(--ulimit nofile=20000:20000 --ulimit nproc=32768:32768)

cleanup() {
  local rc=$?
  podman rm -f "$name" >/dev/null 2>&1 || true
  [ "${CONTAINER_CHECK_KEEP:-}" = 1 ] || podman rmi -f "$image" >/dev/null 2>&1 || true
  if [ $rc -eq 0 ]; then
    printf '\nOK: container check passed in %ds\n' $(($(date +%s) - start_all))
  fi
}
trap cleanup EXIT

stage "tools: podman, runc, debootstrap"
need=()
for t in podman runc debootstrap curl; do command -v "$t" >/dev/null 2>&1 || need+=("$t"); done
if [ ${#need[@]} -gt 0 ]; then
  echo "installing ${need[*]} with apt-get"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq || fail "apt-get update"
  apt-get install -y -qq "${need[@]}" >/dev/null || fail "apt-get install ${need[*]}"
fi
mkdir -p "$work"
printf '[engine]\nruntime = "runc"\n' >"$CONTAINERS_CONF"
podman --version

stage "base image debian:bookworm-slim (debootstrap, imported)"
if podman image exists docker.io/library/debian:bookworm-slim; then
  echo "already in podman's store"
else
  # The mirror apt uses on this machine (deb822 .sources or a one-line sources.list).
  mirror=$(sed -n 's/^URIs: *\([^ ]*\).*/\1/p; s/^deb  *\(\[[^]]*\] *\)\{0,1\}\(http[^ ]*\) .*/\2/p' \
    /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null \
    | grep -m1 '/debian/\{0,1\}$' || true)
  mirror=${mirror:-http://deb.debian.org/debian}
  echo "mirror: $mirror"
  rm -rf "$work/rootfs"
  debootstrap --variant=minbase bookworm "$work/rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 \
    || { tail -n 20 "$work/debootstrap.log"; fail "debootstrap (log: $work/debootstrap.log)"; }
  rm -rf "$work/rootfs/var/cache/apt/archives/"*.deb "$work/rootfs/var/lib/apt/lists/"*
  tar -C "$work/rootfs" -c . | podman import - localhost/debian:bookworm-slim >/dev/null \
    || fail "podman import"
  podman tag localhost/debian:bookworm-slim docker.io/library/debian:bookworm-slim
  rm -rf "$work/rootfs"
fi

stage "build base rust:1-bookworm (that Debian + gcc + this machine's Rust toolchain)"
if podman image exists docker.io/library/rust:1-bookworm; then
  echo "already in podman's store"
else
  sysroot=$(rustc --print sysroot) || fail "no rustc on this machine"
  rustc --version
  ctx="$work/rust-ctx"
  rm -rf "$ctx"
  mkdir -p "$ctx/toolchain"
  # The toolchain without its documentation (800 MB of HTML).
  for d in bin lib libexec etc; do
    [ -d "$sysroot/$d" ] && cp -a "$sysroot/$d" "$ctx/toolchain/"
  done
  # The machine's own extra certificate authorities (a proxy that inspects TLS, as here),
  # so that cargo inside the build reaches crates.io as the host does.
  mkdir -p "$ctx/ca"
  cp /usr/local/share/ca-certificates/*.crt "$ctx/ca/" 2>/dev/null || true
  cat >"$ctx/Containerfile" <<'EOF'
FROM docker.io/library/debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates gcc libc6-dev \
 && rm -rf /var/lib/apt/lists/*
COPY ca/ /usr/local/share/ca-certificates/
RUN update-ca-certificates
COPY toolchain /usr/local
ENV CARGO_HOME=/usr/local/cargo PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
RUN mkdir -p /usr/local/cargo/bin && rustc --version && cargo --version
EOF
  podman build --ulimit nofile=20000:20000 -t docker.io/library/rust:1-bookworm "$ctx" \
    || fail "building the local rust:1-bookworm"
  rm -rf "$ctx"
fi

stage "podman build of the Dockerfile (a release build inside the container)"
# --format docker: the OCI image format has no HEALTHCHECK, and podman drops it there.
podman build --format docker "${run_flags[@]}" -t "$image" -f Dockerfile . || fail "podman build"
podman image ls "$image"
hc=$(podman image inspect "$image" 2>/dev/null \
  | python3 -c 'import json, sys; d = json.load(sys.stdin)[0]; print(d.get("Healthcheck") or d.get("HealthCheck") or (d.get("Config") or {}).get("Healthcheck") or "")' || true)
# A warning, not a failure: how podman reports it differs between versions.
case $hc in *healthz*) echo "HEALTHCHECK kept: $hc" ;; *) echo "warning: podman reports no HEALTHCHECK (${hc:-none})" ;; esac

stage "run the container"
port=${CONTAINER_CHECK_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])' 2>/dev/null || echo 18080)}
podman run -d --name "$name" "${run_flags[@]}" --health-cmd none -p "127.0.0.1:$port:8080" \
  -e ABLATION_WORKERS=1 "$image" >/dev/null || fail "podman run"
api="http://127.0.0.1:$port"
echo "container $name, $api"

stage "wait for GET /healthz 200"
code=""
for _ in $(seq 120); do
  code=$(curl -s -o /dev/null -w '%{http_code}' "$api/healthz" || true)
  [ "$code" = 200 ] && break
  if [ "$(podman inspect -f '{{.State.Running}}' "$name" 2>/dev/null)" != true ]; then
    podman logs "$name" | tail -n 30
    fail "the container stopped"
  fi
  sleep 0.5
done
[ "$code" = 200 ] || { podman logs "$name" | tail -n 30; fail "/healthz answered ${code:-nothing}"; }
curl -s "$api/healthz"
echo
# The image's HEALTHCHECK command, run once inside the container (podman schedules health
# checks with systemd timers, which hosts without systemd lack: the run above disables the
# schedule with --health-cmd none, and the command runs here instead).
podman exec "$name" curl -fsS http://127.0.0.1:8080/healthz >/dev/null \
  || fail "the HEALTHCHECK command failed in the container"
echo "HEALTHCHECK command passed in the container"

stage "plan a job through the container (two-cut, nonlinear-opt)"
job='{"scenario":"two-cut","planner":{"kind":"nonlinear-opt"}}'
resp=$(curl -s -w '\n%{http_code}' -H 'content-type: application/json' -d "$job" "$api/v1/jobs")
[ "$(tail -n1 <<<"$resp")" = 202 ] || fail "POST /v1/jobs: $resp"
id=$(head -n1 <<<"$resp" | sed -n 's/.*"id" *: *"\([^"]*\)".*/\1/p')
[ -n "$id" ] || fail "no job id in: $resp"
echo "job $id accepted"
state=""
for _ in $(seq 240); do
  state=$(curl -s "$api/v1/jobs/$id" | sed -n 's/.*"state" *: *"\([^"]*\)".*/\1/p')
  case $state in succeeded | failed | cancelled) break ;; esac
  sleep 0.5
done
[ "$state" = succeeded ] || { podman logs "$name" | tail -n 30; fail "job $id ended as '${state:-unknown}'"; }
result=$(curl -s -w '\n%{http_code}' "$api/v1/jobs/$id/result")
[ "$(tail -n1 <<<"$result")" = 200 ] || fail "GET /v1/jobs/$id/result: $result"
grep -q '"cuts"' <<<"$result" || fail "the result has no cuts: $(head -c 300 <<<"$result")"
echo "result: $(head -n1 <<<"$result" | head -c 300)..."

stage "stop the container (SIGTERM) and clean up"
podman stop -t 20 "$name" >/dev/null || fail "podman stop"
podman rm "$name" >/dev/null
stage_name="cleanup"
