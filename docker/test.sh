#!/usr/bin/env bash
# The image's test, with Debian's podman (no image can be pulled on these machines): makes a Debian
# bookworm base with mmdebstrap (cached), builds docker/Dockerfile's `runtime-from-host` target
# from this machine's release build, runs it (its /healthz, HEALTHCHECK, a bot session, the
# recording in its volume, a clean stop), then the Compose stack of docker/compose.yaml — three
# instances, PostgreSQL and nginx with TLS, stand-ins for the two from Debian's packages — walks
# bots through the proxy, kills the instance with the most sessions and checks that they resume
# on the others with complete recordings. Prints the image's /healthz and a line for the stack.
#
#   bash docker/test.sh
#
# Needs root and Debian's apt (it installs podman, mmdebstrap, runc and socat when missing, and
# configures podman through its own containers.conf, not /etc), PyPI for podman-compose (Debian's
# 1.0.3 cannot pin the network's subnet or addresses), and the release build (bash
# scripts/setup.sh). Only loopback and the containers' private network are used.
#
# Environment:
#   TOUCHWALKER_IMAGE_CACHE  the base image's tarball and podman-compose are kept here
#                            (default ~/.cache/touchwalker/image)
#   TOUCHWALKER_IMAGE_BUILD  `full` also builds the default target, the build stage included
#                            (rustup, crates.io, npm and PyPI from inside the build: 49 min here)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$(pwd)
TARGET=${CARGO_TARGET_DIR:-$ROOT/target}/release
CACHE=${TOUCHWALKER_IMAGE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/touchwalker/image}
IMAGE=localhost/touchwalker-server:test
POSTGRES_IMAGE=localhost/touchwalker-standin-postgres:15
NGINX_IMAGE=localhost/touchwalker-standin-nginx:1.22
PROJECT=touchwalker-test
PODMAN_COMPOSE_VERSION=1.6.0
TOKEN=lab-test-$RANDOM$RANDOM
START=$(date +%s)

step() { printf '\n==> %s (%ds)\n' "$*" "$(($(date +%s) - START))"; }
info() { printf '    %s\n' "$*"; }
fail() { printf 'docker/test.sh: error: %s\n' "$*" >&2; exit 1; }
since() { echo "$(($(date +%s) - $1))"; }
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
# Polls "$@" every 0.25 s until it succeeds; fails naming $what after $timeout_s seconds.
wait_until() {
  local what=$1 timeout_s=$2
  shift 2
  local deadline=$(($(date +%s) + timeout_s))
  until "$@" >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$deadline" ] || fail "$what: not within ${timeout_s} s"
    sleep 0.25
  done
}

[ "$(id -u)" = 0 ] || fail "run as root (podman's containers, apt-get)"
for binary in touchwalker-server touchwalker-client; do
  [ -x "$TARGET/$binary" ] || fail "$TARGET/$binary missing: bash scripts/setup.sh (or cargo build --release)"
done
command -v python3 >/dev/null || fail "python3 not found"

# --- 1. podman and its configuration ---------------------------------------------------------------
step "podman, mmdebstrap (Debian's packages), podman-compose $PODMAN_COMPOSE_VERSION (PyPI)"
packages=()
for tool in podman:podman mmdebstrap:mmdebstrap runc:runc socat:socat objcopy:binutils openssl:openssl; do
  command -v "${tool%%:*}" >/dev/null || packages+=("${tool#*:}")
done
if [ ${#packages[@]} -gt 0 ]; then
  info "apt-get install -y ${packages[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${packages[@]}" \
    golang-github-containernetworking-plugin-dnsname uidmap >/dev/null
fi
mkdir -p "$CACHE"
# One run at a time on a machine: the Compose network's subnet and the container names are fixed.
exec 9>"$CACHE/lock"
flock -w 900 9 || fail "another docker/test.sh holds $CACHE/lock"
# runc (crun fails on hybrid cgroups) and ulimits within the host's hard limits (a sandbox may
# not raise them); in a file of this test's own, so the machine's podman setup stays as it is.
nofile=$(ulimit -Hn)
nproc=$(ulimit -Hu)
if [ "$nproc" = unlimited ] || [ "$nproc" -gt 32768 ]; then nproc=32768; fi
cat >"$CACHE/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=$nproc:$nproc"]
[engine]
runtime = "runc"
EOF
export CONTAINERS_CONF=$CACHE/containers.conf
compose_dir=$CACHE/podman-compose-$PODMAN_COMPOSE_VERSION
if [ ! -f "$compose_dir/podman_compose.py" ]; then
  python3 -m pip install -q --no-warn-script-location --root-user-action=ignore --target "$compose_dir.tmp" "podman-compose==$PODMAN_COMPOSE_VERSION"
  rm -rf "$compose_dir"
  mv "$compose_dir.tmp" "$compose_dir"
fi
info "$(podman --version), podman-compose $(PYTHONPATH=$compose_dir python3 -m podman_compose version 2>/dev/null | sed -n 's/^podman-compose version //p')"
build() { podman build --pull=never --format docker "$@"; }

# --- 2. the Debian base, made from Debian's packages ----------------------------------------------
step "the base image debian:bookworm-slim"
t=$(date +%s)
if podman image exists docker.io/library/debian:bookworm-slim; then
  info "present in podman's storage"
else
  tarball=$CACHE/debian-bookworm-minbase.tar
  if [ ! -s "$tarball" ]; then
    info "mmdebstrap --variant=minbase bookworm (through this machine's apt mirror)"
    mmdebstrap --variant=minbase --quiet bookworm "$tarball.tmp"
    mv "$tarball.tmp" "$tarball"
  fi
  podman import --quiet --change 'CMD ["bash"]' "$tarball" docker.io/library/debian:bookworm-slim >/dev/null
  info "imported $tarball"
fi
info "base image ready in $(since "$t") s"

# --- 3. the images ------------------------------------------------------------------------------------
step "touchwalker-server image (runtime-from-host: $TARGET/touchwalker-server, .ort, build/web)"
t=$(date +%s)
ENGINE=podman bash docker/build-from-host.sh --pull=never --quiet -t "$IMAGE" >/dev/null
image_build_s=$(since "$t")
image_mb=$(($(podman image inspect -f '{{.Size}}' "$IMAGE") / 1000000))
binary_mb=$(($(podman run --rm --entrypoint stat "$IMAGE" -c %s /usr/local/bin/touchwalker-server 2>/dev/null) / 1000000))
info "built in $image_build_s s: $image_mb MB, the server binary $binary_mb MB"
if [ "${TOUCHWALKER_IMAGE_BUILD:-}" = full ]; then
  step "the default target, build stage included (BUILD_IMAGE=debian:bookworm-slim: rustup in the build)"
  t=$(date +%s)
  # Where the network intercepts TLS, the host trusts the proxy's CA from /usr/local/share/ca-certificates:
  # mounted into the build, the build stage's ca-certificates package takes it in too.
  ca=()
  [ -z "$(ls /usr/local/share/ca-certificates 2>/dev/null)" ] \
    || ca=(-v /usr/local/share/ca-certificates:/usr/local/share/ca-certificates:ro)
  build "${ca[@]}" --ignorefile docker/Dockerfile.dockerignore --build-arg BUILD_IMAGE=docker.io/library/debian:bookworm-slim \
    -f docker/Dockerfile -t localhost/touchwalker-server:full .
  info "built in $(since "$t") s"
fi
step "stand-ins for postgres and nginx (Debian's packages)"
t=$(date +%s)
build --quiet -t "$POSTGRES_IMAGE" docker/standins/postgres >/dev/null
build --quiet -t "$NGINX_IMAGE" docker/standins/nginx >/dev/null
info "built in $(since "$t") s"

WORK=$(mktemp -d /tmp/touchwalker-image-test.XXXXXX)
compose() {
  TOUCHWALKER_IMAGE=$IMAGE TOUCHWALKER_POSTGRES_IMAGE=$POSTGRES_IMAGE TOUCHWALKER_NGINX_IMAGE=$NGINX_IMAGE \
    TOUCHWALKER_STUDY_TOKEN=$TOKEN TOUCHWALKER_ADMIN_TOKEN=$TOKEN-admin TOUCHWALKER_CERTS=$WORK/certs \
    TOUCHWALKER_HTTPS_PORT=127.0.0.1:$HTTPS_PORT TOUCHWALKER_HTTP_PORT=127.0.0.1:$HTTP_PORT \
    PYTHONPATH=$compose_dir python3 -m podman_compose -p "$PROJECT" -f docker/compose.yaml "$@"
}
project_containers() { podman ps -a --format '{{.Names}}' --filter "label=io.podman.compose.project=$PROJECT"; }
cleanup() {
  status=$?
  set +e
  [ -z "${BRIDGE_PID:-}" ] || kill "$BRIDGE_PID" 2>/dev/null
  if [ $status -ne 0 ]; then
    for name in touchwalker-test-single $(project_containers); do
      printf '\n--- podman logs %s (last 30 lines)\n' "$name" >&2
      podman logs --tail 30 "$name" >&2 2>&1
    done
  fi
  podman rm -f -t 0 touchwalker-test-single >/dev/null 2>&1
  if [ -n "${HTTPS_PORT:-}" ]; then
    compose down -v -t 0 >/dev/null 2>&1
    for name in $(project_containers); do podman rm -f -v -t 0 "$name" >/dev/null 2>&1; done
    podman network rm -f "${PROJECT}_touchwalker" >/dev/null 2>&1
    podman volume rm -f "${PROJECT}_recordings" >/dev/null 2>&1
  fi
  rm -rf "$WORK"
  [ $status -eq 0 ] || printf '\ndocker/test.sh: FAILED (exit %s)\n' "$status" >&2
}
trap cleanup EXIT

# --- 4. one container, as the documented `docker run` line -----------------------------------------
step "one container: serve on a published loopback port, a bot session, a clean stop"
t=$(date +%s)
PORT=$(free_port)
mkdir -p "$WORK/data"
chown 10001:10001 "$WORK/data"
# Another port than the image's default: the HEALTHCHECK must follow the configured address.
# (podman without systemd runs no timed healthchecks and says so on stderr: the logs keep that.)
podman run -d --name touchwalker-test-single -p "127.0.0.1:$PORT:9620" -e TOUCHWALKER_LISTEN=0.0.0.0:9620 \
  -e TOUCHWALKER_STUDY_TOKEN="$TOKEN" -v "$WORK/data:/srv/touchwalker/data" "$IMAGE" >/dev/null 2>"$WORK/podman.log"
wait_until "the container's /healthz" 60 curl -fsS "http://127.0.0.1:$PORT/healthz"
healthz=$(curl -fsS "http://127.0.0.1:$PORT/healthz")
podman healthcheck run touchwalker-test-single >/dev/null 2>>"$WORK/podman.log" || fail "the image's HEALTHCHECK failed on a server listening on :9620"
uid=$(podman exec touchwalker-test-single id -u)
[ "$uid" = 10001 ] || fail "the server runs as uid $uid, not the image's user 10001"
"$TARGET/touchwalker-client" bot --url "ws://127.0.0.1:$PORT/ws" --token "$TOKEN" --sessions 2 --seconds 4 \
  --json "$WORK/single.json" >"$WORK/single-bot.log" 2>&1 || { cat "$WORK/single-bot.log" >&2; fail "the bot failed against the container"; }
podman stop -t 20 touchwalker-test-single >/dev/null 2>>"$WORK/podman.log"
code=$(podman inspect -f '{{.State.ExitCode}}' touchwalker-test-single)
[ "$code" = 0 ] || fail "the container exited $code on stop (SIGTERM), not 0"
single=$(python3 - "$WORK/single.json" "$WORK/data/recording.db" <<'EOF'
import json, sqlite3, sys
report = json.load(open(sys.argv[1]))
db = sqlite3.connect(sys.argv[2])
sessions = {s["session_id"]: s for s in report["per_session"]}
assert len(sessions) == 2 and all(s["errors"] == 0 for s in sessions.values()), report["per_session"]
for session_id, session in sessions.items():
    (reason,) = db.execute("SELECT end_reason FROM sessions WHERE session_id = ?", (session_id,)).fetchone()
    assert reason == "bye", f"{session_id} ended {reason!r} in the volume's recording"
    recorded = {t for (t,) in db.execute("SELECT tick FROM frames WHERE session_id = ?", (session_id,))}
    received = {t for first, last in session["tick_ranges"] for t in range(first, last + 1)}
    assert received and received <= recorded, f"{session_id}: {len(received - recorded)} received poses not recorded"
print(f"2 sessions, {sum(s['poses'] for s in sessions.values())} poses, every one recorded in the volume")
EOF
) || fail "the single container's sessions or recording"
single_s=$(since "$t")
info "$single; exit 0 on stop; $single_s s"

# --- 5. the Compose stack ------------------------------------------------------------------------------
step "Compose: 3 instances, PostgreSQL, nginx with TLS (podman-compose)"
t=$(date +%s)
HTTPS_PORT=$(free_port)
HTTP_PORT=$(free_port)
mkdir -p "$WORK/certs"
openssl req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=localhost \
  -addext "subjectAltName=DNS:localhost,IP:127.0.0.1" -keyout "$WORK/certs/privkey.pem" \
  -out "$WORK/certs/fullchain.pem" 2>/dev/null
chmod 644 "$WORK/certs/privkey.pem"
# nginx starts with no instance up: the upstreams are addresses, not names to resolve.
podman run --rm -v "$ROOT/docker/nginx/nginx.conf:/etc/nginx/nginx.conf:ro" \
  -v "$ROOT/docker/nginx/touchwalker-locations.conf:/etc/nginx/touchwalker-locations.conf:ro" \
  -v "$WORK/certs:/etc/nginx/certs:ro" "$NGINX_IMAGE" nginx -t -q >"$WORK/nginx-t.log" 2>&1 \
  || { cat "$WORK/nginx-t.log" >&2; fail "nginx refuses docker/nginx/nginx.conf without the instances"; }
compose down -v -t 0 >/dev/null 2>&1 || true
# podman-compose cannot wait for `depends_on: condition: service_healthy` with podman 4.3 (no
# timed healthchecks without systemd): PostgreSQL first, checked by hand.
compose up -d postgres >"$WORK/compose-up.log" 2>&1 || { cat "$WORK/compose-up.log" >&2; fail "podman-compose up postgres"; }
container() { podman ps -a --format '{{.Names}}' --filter "label=io.podman.compose.project=$PROJECT" \
  --filter "label=com.docker.compose.service=$1" | head -1; }
pg=$(container postgres)
wait_until "PostgreSQL's healthcheck" 60 podman healthcheck run "$pg"
compose up -d >>"$WORK/compose-up.log" 2>&1 || { cat "$WORK/compose-up.log" >&2; fail "podman-compose up"; }
for n in 1 2 3; do
  wait_until "server-$n's HEALTHCHECK" 60 podman healthcheck run "$(container "server-$n")"
done
wait_until "/healthz through nginx (TLS)" 30 curl -fsS --cacert "$WORK/certs/fullchain.pem" "https://localhost:$HTTPS_PORT/healthz"
redirect=$(curl -s -o /dev/null -w '%{http_code}' "http://127.0.0.1:$HTTP_PORT/")
[ "$redirect" = 301 ] || fail "port 80 answers $redirect, not the redirect to https"
up_s=$(since "$t")
info "up in $up_s s"

# The bot speaks ws:// (TLS belongs to a proxy): socat carries it over TLS to nginx, checking
# the certificate.
BRIDGE=$(free_port)
socat "TCP-LISTEN:$BRIDGE,bind=127.0.0.1,reuseaddr,fork" \
  "OPENSSL:127.0.0.1:$HTTPS_PORT,cafile=$WORK/certs/fullchain.pem,verify=1" 2>"$WORK/socat.log" &
BRIDGE_PID=$!
wait_until "the TLS bridge" 10 curl -fsS "http://127.0.0.1:$BRIDGE/healthz"
psql() { podman exec "$pg" psql -U touchwalker -d touchwalker -X -A -t -F $'\t' -v ON_ERROR_STOP=1 -c "$1"; }
SESSIONS=6
SECONDS_WALKED=16
t=$(date +%s)
"$TARGET/touchwalker-client" bot --url "ws://127.0.0.1:$BRIDGE/ws" --token "$TOKEN" --sessions $SESSIONS \
  --seconds $SECONDS_WALKED --gait mixed --ramp-secs 1 --json "$WORK/compose.json" >"$WORK/compose-bot.log" 2>&1 &
BOTS=$!
saved() { [ "$(psql 'SELECT count(*) FROM cluster_session_states')" = "$SESSIONS" ]; }
wait_until "every bot session saved in PostgreSQL" 30 saved
sleep 3
holders=$(psql 'SELECT instance_id, count(*) FROM cluster_session_states GROUP BY 1 ORDER BY 2 DESC, 1')
info "sessions per instance: $(echo "$holders" | tr '\t\n' '= ')"
[ "$(echo "$holders" | wc -l)" = 3 ] || fail "the proxy did not spread the sessions over all three instances: $holders"
killed=$(echo "$holders" | head -1 | cut -f1)
killed_sessions=$(psql "SELECT session_id FROM cluster_session_states WHERE instance_id = '$killed'" | paste -sd,)
# SIGKILL to the server process from outside, as a crash (`podman kill` would count as a stop by
# hand, which the restart policy leaves stopped).
kill -KILL "$(podman inspect -f '{{.State.Pid}}' "$(container "$killed")")"
info "killed $killed's server process (SIGKILL) with sessions $killed_sessions"
wait "$BOTS" || { cat "$WORK/compose-bot.log" >&2; fail "the bots failed through the proxy"; }
sleep 1
ended() { [ "$(psql 'SELECT count(*) FROM sessions WHERE ended_ms IS NULL')" = 0 ]; }
wait_until "every session's end recorded" 10 ended
# Each instance's host name (its container's), which its recording's runs carry.
hosts=$(for n in 1 2 3; do echo "$(podman inspect -f '{{.Config.Hostname}}' "$(container "server-$n")")=server-$n"; done | paste -sd,)
stack=$(python3 - "$WORK/compose.json" "$killed" "$killed_sessions" "$pg" "$hosts" <<'EOF'
import json, subprocess, sys
report = json.load(open(sys.argv[1]))
killed, killed_sessions = sys.argv[2], set(sys.argv[3].split(","))
pg = sys.argv[4]
instance_of_host = dict(pair.split("=") for pair in sys.argv[5].split(","))

def sql(query):
    out = subprocess.run(["podman", "exec", pg, "psql", "-U", "touchwalker", "-d", "touchwalker", "-X", "-A", "-t",
                          "-F", "\t", "-v", "ON_ERROR_STOP=1", "-c", query], check=True, capture_output=True, text=True).stdout
    return [line.split("\t") for line in out.splitlines() if line]


per_session = {s["session_id"]: s for s in report["per_session"]}
assert len(per_session) == 6, report["per_session"]
restored = {}
for session_id, message in sql("SELECT session_id, message FROM events WHERE kind = 'restored' ORDER BY time_ms, event_id"):
    restored.setdefault(session_id, []).append(json.loads(message))
gaps, lost = [], []
for session_id, session in per_session.items():
    resumes, saves = session["resumes"], restored.get(session_id, [])
    assert len(resumes) == len(saves), f"{session_id}: every reconnection resumed a save: {resumes} {saves}"
    if session_id not in killed_sessions:
        assert resumes == [] and session["errors"] == 0, f"{session_id} was not on {killed}: {session}"
        continue
    assert len(resumes) == 1 and resumes[0]["resumed"] and saves[0]["from_instance"] == killed, (resumes, saves)
    gaps.append(resumes[0]["gap_ms"])
    lost.append(resumes[0]["last_tick"] - saves[0]["saved_steps"])
    assert lost[-1] <= 30, f"{session_id} lost {lost[-1]} ticks of motion (at most 1 s)"
    assert gaps[-1] <= 5000, f"{session_id} resumed {gaps[-1]:.0f} ms after its last pose"
# Where each session ended: the instance of its recording's last run (the killed instance's own
# restart is another process, resuming the save as any other instance would).
landed = {session_id: instance_of_host.get(host, host) for session_id, host in
          sql("SELECT s.session_id, r.host FROM sessions s JOIN runs r ON r.run_id = s.run_id")}
ended = dict(sql("SELECT session_id, end_reason FROM sessions"))
missing_total = 0
for session_id, session in per_session.items():
    assert ended.get(session_id) == "bye", f"{session_id} ended {ended.get(session_id)!r}"
    recorded = {int(t) for (t,) in sql(f"SELECT tick FROM frames WHERE session_id = '{session_id}'")}
    received = {t for first, last in session["tick_ranges"] for t in range(first, last + 1)}
    missing = received - recorded
    # A killed instance loses at most its uncommitted batch (record_batch_ms 200: 15 frames).
    allowed = 15 if session_id in killed_sessions else 0
    assert len(missing) <= allowed, f"{session_id}: {len(missing)} received poses not recorded"
    missing_total += len(missing)
assert sql("SELECT count(*) FROM cluster_session_states") == [["0"]], "ended sessions are forgotten"
poses = sum(s["poses"] for s in per_session.values())
where = ", ".join(sorted(landed[s] + (" (restarted)" if landed[s] == killed else "") for s in killed_sessions))
print(f"{len(per_session)} sessions, {poses} poses through nginx; the {len(gaps)} of {killed} resumed from its saves on "
      f"{where}, {min(gaps):.0f}-{max(gaps):.0f} ms after their last pose, {max(0, max(lost))} ticks of motion lost at most, "
      f"every recording ends with bye ({missing_total} frames of the killed batch unrecorded)")
EOF
) || fail "the sessions of the killed instance or the recordings"
walk_s=$(since "$t")
info "$stack"
restarts=$(podman inspect -f '{{.RestartCount}}' "$(container "$killed")")
[ "$restarts" -ge 1 ] || fail "$killed was not restarted by its restart policy (unless-stopped)"
info "$killed was restarted by its restart policy"

step "docker/test.sh passed in $(since "$START") s"
echo "image: $IMAGE ($image_mb MB, binary $binary_mb MB, built in $image_build_s s) /healthz: $healthz"
echo "compose: 3 instances + PostgreSQL + nginx (TLS) up in $up_s s; $stack; walk and checks $walk_s s"
