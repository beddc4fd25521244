#!/usr/bin/env bash
# End-to-end training throughput: environment agent-steps per second consumed
# by the learner (its perf/env_steps_per_s), in local mode with 1 and with 2
# actors (4 simulations each, 10 policy-controlled vehicles per simulation,
# PS-GAIL updates), 150 s each after setup. Usage: scripts/bench-training.sh [ACTOR_COUNTS...]
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bins --workspace
out=out/bench-training
mkdir -p "$out"
cat > "$out/throughput.toml" <<'TOML'
name = "throughput"
algorithm = "ps-gail"
iterations = 0
max_duration_s = 150.0
[curriculum]
agents = [10]
[evaluation]
agent_counts = [10]
episodes = 1
TOML
counts=("$@")
[ ${#counts[@]} -gt 0 ] || counts=(1 2)
for n in "${counts[@]}"; do
    rm -rf "$out/actors-$n"
    target/release/cusgail local --config "$out/throughput.toml" --actors "$n" --out "$out/actors-$n" \
        --data-dir out/local/data > /dev/null
    rate=$(sed 's/\x1b\[[0-9;]*m//g' "$out/actors-$n/logs/learner.log" | grep -o 'perf/env_steps_per_s=[0-9.]*' | tail -1)
    echo "$n actor(s): ${rate#*=} env agent-steps/s consumed by the learner"
done
