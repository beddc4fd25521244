#!/usr/bin/env bash
# The compose cluster under faults, step by step with timings: an experiment
# advances, on two shared-memory and on one gRPC actor each alone; a 20 s
# network cut of an actor; kill -9 of an actor, of replay and of the learner,
# each survived (restart policy, checkpoints, reconnects); `stop` and `up`
# resume the experiment; the two-host layout over TLS; bad input (a wrong
# token, a missing certificate, an unreachable learner) said in the
# containers' logs. Each step asserts on `cusgail exp status` or the logs,
# not on sleeps.
# Needs docker and docker-compose; run by .ci/run where they work.
set -euo pipefail
cd "$(dirname "$0")/.."
project=${CUSGAIL_CLUSTER_PROJECT:-cusgail-test-$$}
compose=(docker-compose -p "$project" -f deploy/docker-compose.yml)
cli=target/release/cusgail
started=$(date +%s)
step() { printf '\033[1mcluster test [%3ds]:\033[0m %s\n' $(( $(date +%s) - started )) "$*"; }
# The bad-input step's one-off containers and their secrets directory.
bad_input=$(mktemp -d)
# The cluster trains deploy/ps-gail.toml with a quarter of its batch, a
# 10-iteration BC warm start and checkpoints every 10 iterations: the same
# algorithm, networks and penalties, in iterations that take a second or
# two on two cores (what the steps below wait for).
test_experiment=$(mktemp -d)
cleanup() {
    docker ps -aq --filter "label=cusgail-test=$project" | xargs -r docker rm -f >/dev/null 2>&1 || true
    [ -n "${CUSGAIL_KEEP_CLUSTER:-}" ] || "${compose[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
    rm -rf "$bad_input" "$test_experiment"
}
trap cleanup EXIT
export CUSGAIL_EXPERIMENT=$test_experiment/ps-gail.toml
sed -e 's/^bc_warm_start_iterations = .*/bc_warm_start_iterations = 10/' \
    -e 's/^checkpoint_every_iterations = .*/checkpoint_every_iterations = 10/' deploy/ps-gail.toml > "$CUSGAIL_EXPERIMENT"
if grep -q '^\[rollout\]' "$CUSGAIL_EXPERIMENT"; then
    echo "deploy/ps-gail.toml now has a [rollout] table: set its batch in the test's copy instead of appending one" >&2; exit 1
fi
printf '\n[rollout]\nbatch = 1024\n' >> "$CUSGAIL_EXPERIMENT"
chmod 755 "$test_experiment" && chmod 644 "$CUSGAIL_EXPERIMENT"
# The experiment's own settings, read back so the steps follow any change.
setting() { sed -n "s/^$1 *= *\([0-9]*\).*/\1/p" "$CUSGAIL_EXPERIMENT"; }

iteration() {
    "$cli" exp --learner http://127.0.0.1:50052 --token-file deploy/token status ps-gail 2>/dev/null |
        sed -n 's/.*: running — iteration \([0-9]*\),.*/\1/p'
}
# Waits up to $2 s until the iteration exceeds $1; prints it.
advances_past() {
    local floor=$1 limit=$2 deadline=$(( $(date +%s) + $2 )) now
    while [ "$(date +%s)" -lt "$deadline" ]; do
        now=$(iteration || true)
        if [ -n "$now" ] && [ "$now" -gt "$floor" ]; then echo "$now"; return 0; fi
        sleep 1
    done
    echo "the iteration did not pass $floor within $limit s" >&2
    "${compose[@]}" ps >&2; "${compose[@]}" logs --tail 20 >&2
    return 1
}
container() { "${compose[@]}" ps -q "$1" | awk "NR == 1"; }
# kill -9 of a container's process from the host: a crash, which the
# restart policy answers (`docker kill` counts as a manual stop instead).
crash() { kill -9 "$(docker inspect -f '{{.State.Pid}}' "$1")"; }
restarts() { docker inspect -f '{{.RestartCount}}' "$1"; }
# Waits up to 120 s until container $1 restarted after $2 restarts and, if
# it has a healthcheck, is healthy again.
restarted() {
    local deadline=$(( $(date +%s) + 120 ))
    while [ "$(date +%s)" -lt "$deadline" ]; do
        if [ "$(restarts "$1")" -gt "$2" ] &&
            docker inspect -f '{{if .State.Health}}{{.State.Health.Status}}{{else}}healthy{{end}}' "$1" | grep -q '^healthy$'; then
            return 0
        fi
        sleep 1
    done
    echo "container $1 did not restart and become healthy within 120 s" >&2; return 1
}

step "building the images"
deploy/build.sh >/dev/null
# The GPU override cannot run here (no GPU): it must at least merge into a
# valid configuration that gives the learner a GPU and trains on it.
gpu=$("${compose[@]}" -f deploy/docker-compose.gpu.yml config)
grep -q -- '--devices=cuda:0' <<<"$gpu" && grep -q 'driver: nvidia' <<<"$gpu"
step "GPU override: a valid configuration (docker-compose config)"
step "up: replay, learner, an actor on gRPC and one on shared memory"
up() { "${compose[@]}" up -d --no-recreate --scale actor="$1" --scale actor-shm="$2" >/dev/null 2>&1; }
up 1 1
now=$(advances_past 4 300); step "training: iteration $now"
# The BC warm start's iterations need no rollouts: what follows is about
# adversarial iterations, which wait for the actors' samples.
warm_start=$(setting bc_warm_start_iterations)
now=$(advances_past $(( warm_start + 1 )) 600); step "past the BC warm start: iteration $now"

# Each transport alone drives training.
# Two of them: their iceoryx2 segments must fit the shared /dev/shm (an
# actor that outgrows it dies of SIGBUS and restarts, silently).
up 0 2; before=$(iteration)
now=$(advances_past "$before" 60)
now=$(advances_past $(( now + 2 )) 60)
for shm_actor in $("${compose[@]}" ps -q actor-shm); do
    [ "$(restarts "$shm_actor")" -eq 0 ] || { echo "a shared-memory actor restarted:" >&2; docker logs --tail 5 "$shm_actor" >&2; exit 1; }
done
step "two shared-memory actors alone, neither restarted: iteration $before → $now"
up 1 0; before=$(iteration)
now=$(advances_past "$before" 60); step "the gRPC actor alone: iteration $before → $now"

# A network cut of 20 s: the gRPC actor (the only one now) reconnects by
# itself and training, which waited for its samples, goes on.
actor=$(container actor); network="${project}_default"
docker network disconnect "$network" "$actor"; cut=$(iteration)
sleep 20
docker network connect "$network" "$actor"; back=$(iteration)
# Replay's rate limiter lets the learner run at most a batch or two ahead.
[ "$back" -le $(( cut + 2 )) ] || { echo "training went on without the cut actor's samples: $cut → $back" >&2; exit 1; }
now=$(advances_past "$back" 120)
step "network cut of the gRPC actor for 20 s (training waits: iteration $cut → $back): reconnected, advancing ($now)"
up 1 1
# Both actors streaming again before one of them is killed.
now=$(advances_past $(( now + 2 )) 120); step "both actors again: iteration $now"

actor=$(container actor); count=$(restarts "$actor")
before=$(iteration); crash "$actor"
now=$(advances_past "$before" 10); step "kill -9 an actor at iteration $before: still advancing within 10 s (iteration $now)"
restarted "$actor" "$count"; step "the actor was restarted"

replay=$(container replay); count=$(restarts "$replay")
crash "$replay"
restarted "$replay" "$count"
before=$(iteration)
now=$(advances_past "$before" 180); step "kill -9 replay: restarted and healthy at iteration $before, advancing again (iteration $now)"

# The iteration the learner container $1 resumed its experiment at, from its
# log since $2 (its `resumed … iteration=N` line); waits up to 240 s.
resumed_at() {
    local deadline=$(( $(date +%s) + 240 )) at
    while [ "$(date +%s)" -lt "$deadline" ]; do
        at=$(docker logs --since "$2" "$1" 2>&1 | sed -n 's/.* resumed .*iteration=\([0-9]*\).*/\1/p' | tail -n 1)
        if [ -n "$at" ]; then echo "$at"; return 0; fi
        sleep 1
    done
    echo "the learner did not resume within 240 s" >&2; return 1
}
period=$(setting checkpoint_every_iterations)
# A learner killed before its first checkpoint would start afresh: wait for
# one (on a loaded machine the steps above can end before it).
advances_past "$period" 600 >/dev/null
learner=$(container learner); count=$(restarts "$learner")
before=$(iteration); since=$(date -u +%Y-%m-%dT%H:%M:%S); crash "$learner"
restarted "$learner" "$count"
first=$(resumed_at "$learner" "$since")
[ "$first" -ge $(( before - period )) ] || { echo "the learner resumed at iteration $first; it was at $before" >&2; exit 1; }
now=$(advances_past "$first" 120)
step "kill -9 the learner at iteration $before: restarted, resumed at $first (checkpoints every $period), advancing ($now)"

before=$(iteration); since=$(date -u +%Y-%m-%dT%H:%M:%S)
"${compose[@]}" stop >/dev/null 2>&1
stopped=$(docker inspect -f '{{.Name}} {{.State.ExitCode}}' $("${compose[@]}" ps -q) | grep -v expert-data | awk '$2 != 0')
[ -z "$stopped" ] || { echo "containers that did not exit 0 on stop: $stopped" >&2; exit 1; }
step "stop: every container exited 0"
up 1 1
first=$(resumed_at "$(container learner)" "$since")
[ "$first" -ge "$before" ] || { echo "after down and up the experiment resumed at $first, before $before" >&2; exit 1; }
now=$(advances_past "$first" 120); step "up again: the experiment resumed at iteration $first and advances ($now)"
"${compose[@]}" down -v >/dev/null 2>&1

# Two hosts over TLS: actors on a network of their own that reaches replay
# and the learner through their gRPC ports alone.
compose=(docker-compose -p "$project" -f deploy/docker-compose.yml -f deploy/docker-compose.two-hosts.yml)
tls=(--learner https://127.0.0.1:50052 --tls-ca deploy/tls/ca.pem)
iteration() {
    "$cli" exp "${tls[@]}" --token-file deploy/token status ps-gail 2>/dev/null |
        sed -n 's/.*: running — iteration \([0-9]*\),.*/\1/p'
}
up 2 0
now=$(advances_past 4 400); step "two hosts over TLS: 2 actors on their own network, training (iteration $now)"
for actor in $("${compose[@]}" ps -q actor); do
    networks=$(docker inspect -f '{{range $name, $_ := .NetworkSettings.Networks}}{{$name}} {{end}}' "$actor")
    volumes=$(docker inspect -f '{{range .Mounts}}{{if .Name}}{{.Name}} {{end}}{{end}}' "$actor")
    ipc=$(docker inspect -f '{{.HostConfig.IpcMode}}' "$actor")
    [ "$networks" = "${project}_edge " ] && [ "$volumes" = "${project}_edge-data " ] && [ "${ipc#container:}" = "$ipc" ] ||
        { echo "an edge actor shares more than the gRPC ports: networks '$networks', volumes '$volumes', ipc $ipc" >&2; exit 1; }
done
plain=$("$cli" exp --learner http://127.0.0.1:50052 --token-file deploy/token status ps-gail 2>&1 || true)
! grep -q "running" <<<"$plain" || { echo "the learner answered plain HTTP/2 in the TLS layout" >&2; exit 1; }
step "the edge actors have their own network and data volume only; the learner refuses plain HTTP/2"

# Bad input, as a user gets it wrong: one-off containers beside the cluster
# on the edge network, under the services' restart policy. Each must say
# in its log what is wrong, and a container that cannot start must not
# restart in a tight loop without saying so each time.
mkdir -p "$bad_input/tls" && cp deploy/tls/ca.pem "$bad_input/tls/"
echo "not-the-cluster-token" > "$bad_input/token"
chmod 644 "$bad_input/token" # readable by the containers' user; writable by its owner only
chmod -R a+rX "$bad_input"
bad() {
    local name="$project-$1"; shift
    docker run -d --name "$name" --label "cusgail-test=$project" --restart unless-stopped --network "${project}_edge" \
        -v "${project}_edge-data:/data:ro" -v "$bad_input:/run/secrets:ro" cusgail:local "$@" >/dev/null
    echo "$name"
}
actor_args=(--replay https://replay:50051 --tls-ca /run/secrets/tls/ca.pem --data /data/merge-expert.mcap
    --sims 1 --history-frames 4 --token-file /run/secrets/token --actor-id 99)
wrong_token=$(bad wrong-token cusgail-actor run --learner https://learner:50052 "${actor_args[@]}")
missing_cert=$(bad missing-cert cusgail-replay --listen 0.0.0.0:50051 --token-file /run/secrets/token \
    --tls-cert /run/secrets/tls/server.pem --tls-key /run/secrets/tls/server-key.pem)
unreachable=$(bad unreachable cusgail-actor run --learner https://learner-gone:50052 "${actor_args[@]}")
# Waits up to 60 s until container $1's log says $2; prints the line.
says() {
    local deadline=$(( $(date +%s) + 60 )) line
    while [ "$(date +%s)" -lt "$deadline" ]; do
        line=$(docker logs "$1" 2>&1 | grep -F -- "$2" | tail -n 1 || true)
        if [ -n "$line" ]; then echo "$line"; return 0; fi
        sleep 1
    done
    echo "container $1 never said '$2'; its log:" >&2; docker logs --tail 20 "$1" >&2; return 1
}
says "$wrong_token" "refused this actor's bearer token" >/dev/null
says "$missing_cert" "cannot read the TLS certificate /run/secrets/tls/server.pem" >/dev/null
unreachable_line=$(says "$unreachable" "learner https://learner-gone:50052")
sleep 30
for container in "$wrong_token" "$missing_cert"; do
    count=$(restarts "$container")
    said=$(docker logs "$container" 2>&1 | grep -c '^error: ' || true)
    # Docker doubles its wait before each restart (from 100 ms); each run says why it stopped.
    [ "$said" -ge "$count" ] && [ "$count" -le 12 ] ||
        { echo "$container restarted $count times in about 40 s, its log says why $said times" >&2; exit 1; }
    step "bad input: ${container#"$project"-} restarted $count times, each saying why: $(docker logs "$container" 2>&1 | grep '^error: ' | tail -n 1)"
done
[ "$(restarts "$unreachable")" -eq 0 ] && [ "$(docker inspect -f '{{.State.Running}}' "$unreachable")" = true ] ||
    { echo "an actor whose learner is unreachable should keep retrying, not exit" >&2; exit 1; }
step "bad input: unreachable learner, the actor keeps retrying with backoff: ${unreachable_line#*WARN }"
step "passed"
