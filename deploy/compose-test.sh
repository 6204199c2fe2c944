#!/usr/bin/env bash
# The compose cluster, for real (.ci/run calls this file when it is executable): builds the
# image offline (deploy/offline-image.sh), brings deploy/docker-compose.yml up with the small
# config deploy/test/compose-test.toml, waits until the learner has done updates and the
# coordinator has moved λ (their Prometheus endpoints, read from inside the project
# network), with two shared-memory actors and one remote actor (profile `remote`: its own IPC
# namespace, gRPC to the learner by service name) and sees the remote one's env steps
# arrive, kills the remote actor's and then a local actor's process and sees each container
# restarted and the new process acting, the learner's updates still rising, restarts the coordinator container and
# sees λ, version and the accepted count resumed exactly, then `down -v`. Then a second,
# short phase on the same image with deploy/test/compose-test-mappo.toml: MAPPO trains (the
# learner's updates rise, no transition is refused) and λ moves, then `down -v` again.
#
# Bounded: every step has a deadline inside one budget (FAIRGNE_COMPOSE_TEST_BUDGET, 900 s,
# the cold release build included). Removes its containers, network, volumes and image on
# every exit, failure and Ctrl-C included, and the imported base image if this run created
# it; the root-filesystem tarball stays cached in target/docker-cache/. Skips (exit 0,
# reason printed) when no Docker engine answers or no Compose is installed.
#   FAIRGNE_COMPOSE_TEST_BREAK=STEP  fail on purpose at STEP (up|updates|actor|coordinator|mappo),
#                                    to check the cleanup
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"

skip() {
  echo "compose-test: SKIP: $*"
  exit 0
}
fail() {
  echo "compose-test: FAIL: $*" >&2
  exit 1
}
log() { printf '[compose-test %4ss] %s\n' "$SECONDS" "$*"; }

command -v docker >/dev/null || skip "docker is not on PATH"
timeout 20 docker info >/dev/null 2>&1 || skip "no Docker engine answers (docker info)"
if docker compose version >/dev/null 2>&1; then
  compose=(docker compose)
elif command -v docker-compose >/dev/null; then
  compose=(docker-compose)
else
  skip "neither 'docker compose' nor 'docker-compose' is installed"
fi

# The whole test, start to `down`, must end within this many seconds.
budget=${FAIRGNE_COMPOSE_TEST_BUDGET:-900}
project=fairgne-ci-$$-$RANDOM
image=fairgne-ci:$project
work=$(mktemp -d)
dc=("${compose[@]}" -p "$project" -f deploy/docker-compose.yml)
# Both kinds of actor: 2 over shared memory, 1 over gRPC in its own IPC namespace.
export FAIRGNE_IMAGE=$image FAIRGNE_ACTORS=2 FAIRGNE_REMOTE_ACTORS=1 COMPOSE_PROFILES=remote RUST_LOG=info

cleanup() {
  local rc=$?
  if ((rc != 0)); then
    log "failed; last logs:"
    timeout 30 "${dc[@]}" logs --no-color --tail 40 2>&1 || true
  fi
  timeout 120 "${dc[@]}" down -v --remove-orphans --timeout 10 >/dev/null 2>&1 || true
  # Whatever `down` missed (a hung engine call, a container started by hand).
  docker ps -aq --filter "label=com.docker.compose.project=$project" | xargs -r docker rm -f >/dev/null 2>&1 || true
  docker network ls -q --filter "label=com.docker.compose.project=$project" | xargs -r docker network rm >/dev/null 2>&1 || true
  docker volume ls -q --filter "label=com.docker.compose.project=$project" | xargs -r docker volume rm >/dev/null 2>&1 || true
  docker image rm "$image" >/dev/null 2>&1 || true
  # The engine as this test found it: a base image this run imported goes too (the
  # tarball it came from stays cached, so the next run imports it again in seconds).
  if [[ -f $work/offline.log ]]; then
    grep -oE 'docker import .* -> fairgne-base:[^ ]+' "$work/offline.log" | sed 's/.* -> //' |
      xargs -r docker image rm >/dev/null 2>&1 || true
  fi
  rm -rf "$work"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

left() { echo $((budget - SECONDS)); }
# wait_for DESCRIPTION SECONDS COMMAND...: polls once a second; fails past the deadline.
wait_for() {
  local what=$1 limit=$2
  shift 2
  ((limit > $(left))) && limit=$(left)
  local until=$((SECONDS + limit))
  until "$@" >/dev/null 2>&1; do
    ((SECONDS < until)) || fail "timed out after ${limit}s waiting for: $what"
    sleep 1
  done
  log "ok: $what"
}

# A copy readable by the containers' uid 10001 whatever this checkout's umask was.
cp deploy/test/compose-test.toml "$work/config.toml"
chmod 0755 "$work"
chmod 0644 "$work/config.toml"
export FAIRGNE_CONFIG=$work/config.toml

log "building $image offline"
FAIRGNE_IMAGE=$image timeout "$(left)" deploy/offline-image.sh 2>&1 | tee "$work/offline.log"

# Reads a metric of a service over the project network (nothing is published to the host).
LEARNER_UPDATES_METRIC=fairgne_learner_updates_total
metric() {
  local service=$1 port=$2 name=$3
  timeout 20 "${dc[@]}" exec -T "$service" curl -fsS "http://127.0.0.1:$port/metrics" |
    awk -v n="$name" '$1 == n { print $2; found = 1 } END { exit !found }'
}
metric_above() { # metric_above SERVICE PORT NAME THRESHOLD
  local v
  v=$(metric "$1" "$2" "$3") || return 1
  awk -v v="$v" -v t="$4" 'BEGIN { exit !(v > t) }'
}
breaks() { [[ ${FAIRGNE_COMPOSE_TEST_BREAK:-} == "$1" ]] && fail "deliberate failure at step '$1'"; true; }
healthy() { [[ $(docker inspect -f '{{.State.Health.Status}}' "$1" 2>/dev/null) == healthy ]]; }
# (awk, not head: head would close the pipe early and pipefail turn the SIGPIPE into a failure)
container() { timeout 20 "${dc[@]}" ps -q "$1" | awk 'NR == 1'; }

log "up"
timeout "$(left)" "${dc[@]}" up -d
breaks up
coord=$(container dual-coordinator)
wait_for "coordinator healthy" 60 healthy "$coord"
wait_for "learner healthy" 90 healthy "$(container learner)"
wait_for "learner updates > 0" 180 metric_above learner 9101 "$LEARNER_UPDATES_METRIC" 0
wait_for "coordinator moved lambda (tau 0.99 is unreachable)" 180 \
  metric_above dual-coordinator 9100 fairgne_dual_lambda 0
log "learner updates $(metric learner 9101 "$LEARNER_UPDATES_METRIC"), lambda $(metric dual-coordinator 9100 fairgne_dual_lambda) (version $(metric dual-coordinator 9100 fairgne_dual_version))"
breaks updates

wait_for "the remote actor's env steps reach the learner (gRPC)" 120 \
  metric_above learner 9101 'fairgne_learner_env_steps_received_total{transport="grpc"}' 0
log "ok: env steps by transport: shm $(metric learner 9101 'fairgne_learner_env_steps_received_total{transport="shm"}'), grpc $(metric learner 9101 'fairgne_learner_env_steps_received_total{transport="grpc"}')"

# kill_actor SERVICE: kill -9 the fairgne-actor process of SERVICE's first container, see the
# container restarted and the new process deliver episodes.
kill_actor() {
  local actor restarts0 started
  actor=$(container "$1")
  restarts0=$(docker inspect -f '{{.RestartCount}}' "$actor")
  # (bash's builtin kill: the image has no procps)
  # shellcheck disable=SC2016 # expanded by the bash inside the container
  timeout 20 docker exec "$actor" bash -c 'for p in /proc/[0-9]*; do
    if [[ $(tr "\0" " " <"$p/cmdline") == fairgne-actor* ]]; then kill -KILL "${p#/proc/}"; fi
  done'
  restarted() { (($(docker inspect -f '{{.RestartCount}}' "$actor") > restarts0)) &&
    [[ $(docker inspect -f '{{.State.Status}}' "$actor") == running ]]; }
  wait_for "killed $1 restarted (restart: on-failure)" 60 restarted
  started=$(docker inspect -f '{{.State.StartedAt}}' "$actor")
  # (grep without -q reads to the end: no SIGPIPE for pipefail to report)
  acting() { timeout 20 docker logs --since "$started" "$actor" 2>&1 | grep -E 'status steps=[0-9]+ .* reports_delivered=[1-9]' >/dev/null; }
  wait_for "restarted $1 delivers episodes" 60 acting
}

log "kill -9 the remote actor's process"
grpc_steps=$(metric learner 9101 'fairgne_learner_env_steps_received_total{transport="grpc"}')
kill_actor remote-actor
wait_for "the restarted remote actor streams again (grpc env steps > $grpc_steps)" 60 \
  metric_above learner 9101 'fairgne_learner_env_steps_received_total{transport="grpc"}' "$grpc_steps"

log "kill -9 one shared-memory actor's process (docker kill would count as a manual stop: no restart)"
kill_actor actor
breaks actor
updates=$(metric learner 9101 "$LEARNER_UPDATES_METRIC")
wait_for "training continues (learner updates > $updates)" 120 \
  metric_above learner 9101 "$LEARNER_UPDATES_METRIC" "$updates"

log "restart the coordinator container"
timeout 60 "${dc[@]}" restart dual-coordinator >/dev/null
wait_for "coordinator healthy again" 60 healthy "$coord"
breaks coordinator
# The graceful stop writes the state; the restart must resume exactly that λ and version.
logs=$(docker logs "$coord" 2>&1)
stopped=$(grep -E ' stopped lambda=' <<<"$logs" | tail -n 1 | grep -oE 'lambda=[^ ]+ version=[0-9]+ accepted=[0-9]+') ||
  fail "no 'stopped' line in the coordinator's log"
resumed=$(grep -E ' resumed ' <<<"$logs" | tail -n 1 | grep -oE 'lambda=[^ ]+ version=[0-9]+ accepted=[0-9]+') ||
  fail "no 'resumed' line in the coordinator's log"
[[ $stopped == "$resumed" ]] || fail "coordinator stopped at '$stopped' but resumed at '$resumed'"
[[ $stopped != *"version=0 "* ]] || fail "lambda never moved before the restart ($stopped)"
log "ok: coordinator resumed at $resumed"
# And what it serves afterwards continues from there (λ may move on; the version only grows).
v_stopped=$(grep -oE 'version=[0-9]+' <<<"$stopped" | cut -d= -f2)
wait_for "coordinator serves version >= $v_stopped" 30 \
  metric_above dual-coordinator 9100 fairgne_dual_version $((v_stopped - 1))
updates=$(metric learner 9101 "$LEARNER_UPDATES_METRIC")
wait_for "training continues after the coordinator restart" 120 \
  metric_above learner 9101 "$LEARNER_UPDATES_METRIC" "$updates"

down_clean() {
  log "down -v"
  timeout 120 "${dc[@]}" down -v --timeout 30 >/dev/null
  local leftover
  leftover=$(docker ps -aq --filter "label=com.docker.compose.project=$project"
    docker network ls -q --filter "label=com.docker.compose.project=$project"
    docker volume ls -q --filter "label=com.docker.compose.project=$project")
  [[ -z $leftover ]] || fail "left behind after down -v: $leftover"
}
down_clean

log "phase 2: MAPPO on the same image"
cp deploy/test/compose-test-mappo.toml "$work/config.toml"
chmod 0644 "$work/config.toml"
timeout "$(left)" "${dc[@]}" up -d
breaks mappo
wait_for "learner healthy (MAPPO)" 90 healthy "$(container learner)"
wait_for "MAPPO learner updates > 1" 180 metric_above learner 9101 "$LEARNER_UPDATES_METRIC" 1
wait_for "coordinator moved lambda (MAPPO)" 180 \
  metric_above dual-coordinator 9100 fairgne_dual_lambda 0
invalid=$(metric learner 9101 'fairgne_learner_transitions_total{outcome="invalid"}')
[[ $invalid == 0 ]] || fail "the learner refused $invalid transitions of the MAPPO actors"
log "MAPPO learner updates $(metric learner 9101 "$LEARNER_UPDATES_METRIC"), stale episodes $(metric learner 9101 fairgne_learner_episodes_stale_total), lambda $(metric dual-coordinator 9100 fairgne_dual_lambda)"
down_clean
log "pass ($SECONDS s)"
