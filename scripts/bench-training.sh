#!/usr/bin/env bash
# End-to-end training throughput: environment agent-steps per second consumed
# by the learner over the steady part of a 150 s PS-GAIL run (from its third
# logged iteration to its last, by the timestamps and `env_steps` of its log
# lines), 4 simulations per actor with 10 policy-controlled vehicles each.
#
#   scripts/bench-training.sh [RUN...]
#
# RUN is local:N (local mode, N actors on shared memory; local:N:S with S
# simulations per actor instead of 4, local:N:S:B also with a rollout batch
# of B samples instead of 4096), lockstep:N (the
# same in lock-step mode, `cusgail local --lockstep`, over 200 iterations:
# lock-step needs an iteration count instead of a duration), compose:N (the
# compose cluster, deploy/docker-compose.yml, with N shared-memory actor
# containers) or compose-grpc:N (N gRPC actor containers). Default: local:1
# local:2, then compose:1 compose:2 where docker-compose works. Both train on
# the same expert data (local mode's default, which the cluster's data job
# makes the same way) with the same replay settings.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bins --workspace
out=out/bench-training
mkdir -p "$out"
duration=150
# The experiment, named $1; $2 is a line of [evaluation] data for the
# cluster; $3 the rollout batch (default 4096).
experiment() {
    cat <<TOML
name = "$1"
algorithm = "ps-gail"
iterations = 0
max_duration_s = $duration.0
[curriculum]
agents = [10]
[rollout]
batch = ${3:-4096}
[evaluation]
agent_counts = [10]
episodes = 1
$2
TOML
}
# env agent-steps/s between the third and the last iteration line of a learner log (stdin).
steady_rate() {
    .venv/bin/python -c '
import re, sys
from datetime import datetime
points = []
for line in sys.stdin:
    m = re.search(r"^(\S+Z)\s.*\biteration=(\d+) env_steps=(\d+)", re.sub(r"\x1b\[[0-9;]*m", "", line))
    if m:
        points.append((datetime.fromisoformat(m[1].replace("Z", "+00:00")).timestamp(), int(m[3])))
if len(points) < 5:
    sys.exit(f"only {len(points)} iterations logged: too few for a rate")
(t0, s0), (t1, s1) = points[2], points[-1]
print(f"{(s1 - s0) / (t1 - t0):.0f} env agent-steps/s over {len(points) - 3} iterations ({t1 - t0:.0f} s)")'
}

# local_run N[:SIMS[:BATCH]] [lockstep]
local_run() {
    local n sims batch lockstep=${2:-} flags=()
    IFS=: read -r n sims batch <<< "$1"
    sims=${sims:-4} batch=${batch:-4096}
    [[ "$n$sims$batch" =~ ^[0-9]+$ ]] || { echo "bad run '$1': N[:SIMS[:BATCH]], whole numbers" >&2; exit 2; }
    local dir="$out/local-$n-$sims-$batch${lockstep:+-lockstep}"
    rm -rf "$dir"
    experiment "throughput" "" "$batch" > "$out/throughput.toml"
    if [ -n "$lockstep" ]; then
        sed -i 's/^iterations = 0$/iterations = 200/' "$out/throughput.toml"
        flags=(--lockstep)
    fi
    target/release/cusgail local --config "$out/throughput.toml" --actors "$n" --sims "$sims" "${flags[@]}" \
        --out "$dir" --data-dir out/local/data > /dev/null
    echo "local mode${lockstep:+ in lock-step}, $n actor(s) × $sims simulations, batch $batch: $(steady_rate < "$dir/logs/learner.log")"
}

project=cusgail-bench
compose=(docker-compose -p "$project" -f deploy/docker-compose.yml)
compose_run() {
    local transport=$1 n=$2 name="throughput-$1-$2"
    local shm=$n grpc=0
    [ "$transport" = shm ] || { shm=0; grpc=$n; }
    experiment "$name" 'data = "/data/offramp-expert.mcap"
validation_data = "/data/arterial-validation.mcap"' > "$out/$name.toml"
    # Replay's and the learner's checkpoints of an earlier run go; the data stays.
    "${compose[@]}" down > /dev/null 2>&1
    docker run --rm -v "${project}_data:/data" cusgail:local rm -rf /data/replay /data/experiments
    CUSGAIL_EXPERIMENT="$PWD/$out/$name.toml" "${compose[@]}" up -d --scale actor="$grpc" --scale actor-shm="$shm" > /dev/null 2>&1
    local deadline=$(( $(date +%s) + duration + 900 )) state=""
    until [[ "$state" =~ :\ (stopped|failed) ]]; do
        [ "$(date +%s)" -lt "$deadline" ] || { echo "$name did not finish" >&2; "${compose[@]}" logs --tail 20 >&2; return 1; }
        sleep 5
        state=$(target/release/cusgail exp --learner http://127.0.0.1:50052 --token-file deploy/token status "$name" 2>/dev/null || true)
    done
    echo "compose cluster, $n $transport actor container(s): $(docker logs "$("${compose[@]}" ps -q learner)" 2>&1 | steady_rate)"
}

runs=("$@")
if [ ${#runs[@]} -eq 0 ]; then
    runs=(local:1 local:2)
    if command -v docker-compose > /dev/null && docker info > /dev/null 2>&1; then runs+=(compose:1 compose:2); fi
fi
for run in "${runs[@]}"; do
    case "$run" in
        compose*:*) [ -n "${built:-}" ] || { deploy/build.sh > /dev/null; built=1; } ;;
    esac
    case "$run" in
        local:*) local_run "${run#local:}" ;;
        lockstep:*) local_run "${run#lockstep:}" lockstep ;;
        compose:*) compose_run shm "${run#compose:}" ;;
        compose-grpc:*) compose_run grpc "${run#compose-grpc:}" ;;
        *) echo "unknown run '$run': local:N, lockstep:N, compose:N or compose-grpc:N" >&2; exit 2 ;;
    esac
done
[ -z "${built:-}" ] || "${compose[@]}" down -v > /dev/null 2>&1
