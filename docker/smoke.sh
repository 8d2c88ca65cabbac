#!/usr/bin/env bash
# docker/smoke.sh: build the image and run the compose stack for real, in secure mode.
#
# Builds docker/Dockerfile with podman (or docker, when a Docker engine answers) on a base image
# made here when none is given (debootstrap of Debian bookworm: python3 3.11, no image registry
# needed), starts docker/compose.yaml (secure-init, router, repair, recorder, a scripted operator
# on walls), waits for the operator's episode to be recorded and repaired, and checks, inside
# the recorder's container with pathmod's own checker, that the repaired path is valid (no
# colliding node, no invalid edge, one component, start to goal). Exits 0 when it is, 1 when
# anything failed, 77 when there is no container engine (the test skips on that).
#
#   docker/smoke.sh                    # everything; the base image is made once and reused
#   BASE=python:3.11-slim docker/smoke.sh   # a registry's base instead
#   SMOKE_KEEP=1 docker/smoke.sh       # leave the stack running to look at it
#
# Traps of podman on these machines (shared/FIELD_NOTES.md, "Containers without Docker Hub"):
# crun fails (cgroups hybrid mode): runc; raising rlimits is refused: fixed ulimits; pip in the
# build needs the host's CA bundle. All three are set in a containers.conf made for this run,
# so podman-compose's own podman calls get them too.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
T0=$(date +%s)
say() { echo "smoke: [$(( $(date +%s) - T0 )) s] $*"; }

ENGINE=${ENGINE:-}
if [ -z "$ENGINE" ]; then
  if command -v podman >/dev/null 2>&1; then ENGINE=podman
  elif command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then ENGINE=docker
  else echo "smoke: SKIP: no container engine (podman not installed, no Docker engine answering)"; exit 77; fi
fi
PROJECT=${SMOKE_PROJECT:-pathmod-smoke-$$}  # its own containers, network and volumes: runs may overlap
IMAGE=${SMOKE_IMAGE:-localhost/pathmod:smoke}
CA=/etc/ssl/certs/ca-certificates.crt
WORK=$(mktemp -d /tmp/pathmod-smoke.XXXXXX)

if [ "$ENGINE" = podman ]; then
  command -v podman-compose >/dev/null 2>&1 || { echo "smoke: FAILED: podman-compose is not installed"; exit 1; }
  cat >"$WORK/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=4096:4096"]
[engine]
runtime = "runc"
EOF
  export CONTAINERS_CONF="$WORK/containers.conf"
  COMPOSE=(podman-compose -p "$PROJECT")
  RUNTIME="runc $(runc --version | head -1 | awk '{print $3}')"
else
  COMPOSE=(docker compose -p "$PROJECT")
  RUNTIME="docker's"
fi
say "engine $($ENGINE --version), runtime $RUNTIME"

# --- the base image --------------------------------------------------------------------------
if [ -z "${BASE:-}" ]; then
  BASE=localhost/pathmod-base-bookworm:latest
  if ! $ENGINE image exists "$BASE" 2>/dev/null && ! $ENGINE image inspect "$BASE" >/dev/null 2>&1; then
    command -v debootstrap >/dev/null 2>&1 || { echo "smoke: FAILED: no base image and no debootstrap (apt-get install debootstrap, or set BASE)"; exit 1; }
    say "making the base image $BASE with debootstrap (bookworm, minbase + python3; about 2 min)"
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
      bookworm "$WORK/rootfs" http://deb.debian.org/debian >"$WORK/debootstrap.log" 2>&1 \
      || { tail -20 "$WORK/debootstrap.log"; echo "smoke: FAILED: debootstrap"; exit 1; }
    tar -C "$WORK/rootfs" -c . | $ENGINE import - "$BASE" >/dev/null
    rm -rf "$WORK/rootfs"
  fi
fi
say "base image $BASE"

# --- the image -------------------------------------------------------------------------------
BUILD=("$ENGINE" build -f docker/Dockerfile -t "$IMAGE" --build-arg "BASE=$BASE")
[ -f "$CA" ] && [ "$ENGINE" = podman ] && BUILD+=(-v "$CA:$CA:ro")
say "building $IMAGE"
"${BUILD[@]}" . >"$WORK/build.log" 2>&1 || { tail -30 "$WORK/build.log"; echo "smoke: FAILED: image build"; exit 1; }
grep -E "Successfully installed|Using cache" "$WORK/build.log" | sed 's/^/  build: /' | cut -c1-160 | head -4
say "image $IMAGE: $($ENGINE image inspect "$IMAGE" --format '{{.Size}}' | awk '{printf "%.0f MB", $1/1e6}')"

# --- the stack -------------------------------------------------------------------------------
# the compose file as written, with the image it names replaced by the one just built
# and without the router's port published on the host (7447 is pathmod's default: a router of
# this machine may hold it; the check runs inside the stack)
sed -e "s#image: pathmod:latest#image: $IMAGE#" -e "s#context: \.\.#context: $ROOT#" \
    -e '/^    ports:$/,+1d' docker/compose.yaml >"$WORK/compose.yaml"
grep -q 7447:7447 "$WORK/compose.yaml" && { echo "smoke: FAILED: could not unpublish the router's port"; exit 1; }
cleanup() {
  if [ -z "${SMOKE_KEEP:-}" ]; then
    "${COMPOSE[@]}" -f "$WORK/compose.yaml" down -v >"$WORK/down.log" 2>&1 || true
    rm -rf "$WORK"
  else
    echo "smoke: left running (${COMPOSE[*]} -f $WORK/compose.yaml down -v)"
  fi
}
trap cleanup EXIT
"${COMPOSE[@]}" -f "$WORK/compose.yaml" down -v >/dev/null 2>&1 || true
say "starting the compose stack (secure mode)"
"${COMPOSE[@]}" -f "$WORK/compose.yaml" up -d >"$WORK/up.log" 2>&1 || { tail -30 "$WORK/up.log"; echo "smoke: FAILED: compose up"; exit 1; }

name() {  # the container of a compose service (podman-compose: PROJECT_svc_1, docker: PROJECT-svc-1)
  $ENGINE ps -a --format '{{.Names}}' | grep -E "^${PROJECT}[-_]$1[-_]1$" | head -1
}
REC=$(name recorder); OP=$(name operator)
[ -n "$REC" ] && [ -n "$OP" ] || { $ENGINE ps -a; echo "smoke: FAILED: no recorder or operator container"; exit 1; }

# the operator records one episode (--duration default 4 s) and exits; then the repair service's
# answer lands in recordings/<episode>/repaired.npy
for _ in $(seq 1 240); do
  state=$($ENGINE inspect "$OP" --format '{{.State.Status}}' 2>/dev/null || echo gone)
  [ "$state" = exited ] && break
  sleep 1
done
OPRC=$($ENGINE inspect "$OP" --format '{{.State.ExitCode}}')
say "operator exited with $OPRC:"
$ENGINE logs "$OP" 2>&1 | tail -8 | sed 's/^/  operator: /'
[ "$OPRC" = 0 ] || { for s in router repair recorder; do $ENGINE logs "$(name $s)" 2>&1 | tail -15 | sed "s/^/  $s: /"; done; echo "smoke: FAILED: the operator"; exit 1; }
EP=""
for _ in $(seq 1 120); do
  EP=$($ENGINE exec "$REC" sh -c 'for d in recordings/*/; do [ -f "$d/repaired.npy" ] && basename "$d"; done' 2>/dev/null | head -1 || true)
  [ -n "$EP" ] && break
  sleep 1
done
[ -n "$EP" ] || { $ENGINE logs "$REC" 2>&1 | tail -20 | sed 's/^/  recorder: /'; echo "smoke: FAILED: no repaired path stored"; exit 1; }
say "episode $EP recorded and repaired; the recorder's episode list through the viewer identity:"
$ENGINE exec "$REC" pathmod recorder list -c /home/pathmod/secure/viewer.json5 --cfg connect/timeout_ms:30000 2>&1 \
  | grep -E '"(episode|status|samples|lost|scene|repaired|repair_ready_ms)"' | sed 's/^ */  /' || true
# the fast paths, not the fallbacks: the image's C loops load in the running container
# (the ones pip built at install, not compiled at first use)
$ENGINE exec "$REC" python -c "from pathmod.validity import cbuild, cloop; from pathmod import feedback; feedback._load(); \
pre = all(cbuild.prebuilt(src, stem) for stem, src in cbuild.SOURCES.items()); \
print('  C loops:', ('built at install, loaded' if pre else 'NOT built at install') if cloop.load() else 'NOT loaded: ' + str(cloop.load.error))" 2>&1 | tee "$WORK/cloop.txt"
grep -q "built at install, loaded" "$WORK/cloop.txt" || { echo "smoke: FAILED: the C loops are not the install's"; exit 1; }
say "checking the repaired path inside the recorder's container (pathmod check walls ... --json):"
$ENGINE exec "$REC" pathmod check walls "recordings/$EP/repaired.npy" --json >"$WORK/check.json" 2>"$WORK/check.err" \
  || { cat "$WORK/check.err"; echo "smoke: FAILED: pathmod check"; exit 1; }
cat "$WORK/check.err" | sed 's/^/  /'
python3 - "$WORK/check.json" <<'EOF'
import json, sys
m = json.load(open(sys.argv[1]))
m = m.get("metrics", m)
print("  " + ", ".join(f"{k} {m[k]}" for k in ("length", "nodes", "colliding_nodes", "invalid_edges", "components", "connects") if k in m))
ok = m["colliding_nodes"] == 0 and m["invalid_edges"] == 0 and m["components"] == 1
sys.exit(0 if ok else 1)
EOF
say "PASSED: the stack ran in secure mode and the repaired path came back valid"
