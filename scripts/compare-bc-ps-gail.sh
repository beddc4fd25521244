#!/usr/bin/env bash
# The experiment of EXPERIMENTS.md: BC (experiments/bc.toml) against PS-GAIL
# (experiments/ps-gail.toml, the default) in local mode, one run of each per
# seed, all on the same data (generated into OUT/data on the first run) and
# evaluated on the same test episodes; ends with the Markdown summary.
# A run whose evaluation is already in OUT is not repeated.
#
#   scripts/compare-bc-ps-gail.sh [OUT [SEED ...]]    (default: out/compare 1 2 3 4 5)
#
# About 12 minutes per PS-GAIL run and half a minute per BC run on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."

out=${1:-out/compare}
seeds=("${@:2}")
[ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3 4 5)

scripts/setup.sh
cargo build --release --locked --bins --workspace

data=$out/data
for seed in "${seeds[@]}"; do
    for algorithm in ps-gail bc; do
        run=$out/$algorithm-seed$seed
        if compgen -G "$run/experiments/$algorithm/evaluation-v*.json" >/dev/null; then
            echo "compare: $run is done, kept" >&2
            continue
        fi
        actors=2
        [ "$algorithm" = bc ] && actors=1 # BC has no rollouts to collect
        echo "compare: $algorithm, seed $seed → $run" >&2
        target/release/cusgail local --config "experiments/$algorithm.toml" --seed "$seed" --actors $actors \
            --out "$run" --data-dir "$data"
    done
done
.venv/bin/python python/compare_runs.py "$out"
