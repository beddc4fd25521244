#!/usr/bin/env bash
# The comparisons of EXPERIMENTS.md: local mode with each experiment config
# (experiments/<name>.toml) and each seed, all on the same data (generated
# into OUT/data on the first run) and evaluated on the same test episodes;
# ends with the Markdown summary (python/compare_runs.py). A run whose
# evaluation is already in OUT is not repeated.
#
#   scripts/compare.sh [--configs A,B,...] [OUT [SEED ...]]
#       (default: --configs ps-gail,bc out/compare 1 2 3 4 5)
#
# A config is a name under experiments/ or a path to a TOML file; the run
# is named after the file. On 2 cores: about 12 min per PS-GAIL run,
# 17 min per Cus-GAIL run and half a minute per BC run.
set -euo pipefail
cd "$(dirname "$0")/.."

configs=ps-gail,bc
if [ "${1:-}" = --configs ]; then
    configs=$2
    shift 2
fi
out=${1:-out/compare}
seeds=("${@:2}")
[ ${#seeds[@]} -gt 0 ] || seeds=(1 2 3 4 5)

scripts/setup.sh
cargo build --release --locked --bins --workspace
# The runs use a copy of this build, so rebuilding meanwhile changes none of them.
bin=$out/bin
mkdir -p "$bin"
cp target/release/cusgail target/release/cusgail-actor target/release/cusgail-learner target/release/cusgail-replay "$bin"/

data=$out/data
IFS=, read -r -a configs <<<"$configs"
for seed in "${seeds[@]}"; do
    for config in "${configs[@]}"; do
        [ -f "$config" ] || config=experiments/$config.toml
        [ -f "$config" ] || { echo "compare: no experiment config $config" >&2; exit 2; }
        name=$(sed -n 's/^name *= *"\(.*\)"/\1/p' "$config" | head -1)
        run=$out/$(basename "$config" .toml)-seed$seed
        if compgen -G "$run/experiments/$name/evaluation-v*.json" >/dev/null; then
            echo "compare: $run is done, kept" >&2
            continue
        fi
        actors=2
        grep -q '^algorithm *= *"bc"' "$config" && actors=1 # BC has no rollouts to collect
        echo "compare: $config, seed $seed → $run" >&2
        "$bin"/cusgail local --config "$config" --seed "$seed" --actors $actors \
            --out "$run" --data-dir "$data"
    done
done
.venv/bin/python python/compare_runs.py "$out"
