#!/usr/bin/env bash
# Import throughput: rows per second of `cusgail data import` (parse, resample,
# derive, map onto the road, write the data set) beside pandas' read_csv of the
# same NGSIM CSV (parsing alone, timed inside Python), and of the SUMO FCD import. The files are
# local mode's default training data (10 minutes of the merge segment)
# exported by `cusgail data export`. Usage: scripts/bench-import.sh
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bins --workspace
cli=target/release/cusgail
out=out/bench-import
mkdir -p "$out"
source=out/local/data/merge-expert.mcap
[ -s "$source" ] || "$cli" data generate --scenario merge --minutes 10 --seed 1 --no-scene --out "$source" > /dev/null
"$cli" data export --format ngsim "$source" --out "$out/merge.csv" > /dev/null
"$cli" data export --format sumo-fcd "$source" --out "$out/merge.fcd.xml" > /dev/null
rows=$(( $(wc -l < "$out/merge.csv") - 1 ))
# Median of three wall-clock runs of "$@", in seconds.
median_s() {
    local runs=()
    for _ in 1 2 3; do
        local start=$(date +%s.%N)
        "$@" > /dev/null
        runs+=("$(echo "$(date +%s.%N) - $start" | bc)")
    done
    printf '%s\n' "${runs[@]}" | sort -n | sed -n 2p
}
report() { printf '%-44s %8.2f s  %10.0f rows/s\n' "$1" "$2" "$(echo "$rows / $2" | bc -l)"; }
echo "$rows rows ($(du -h "$out/merge.csv" | cut -f1) CSV, $(du -h "$out/merge.fcd.xml" | cut -f1) FCD)"
report "cusgail data import --format ngsim" "$(median_s "$cli" data import --format ngsim "$out/merge.csv" --road merge --no-scene --out "$out/ngsim.mcap")"
report "cusgail data import --format sumo-fcd" "$(median_s "$cli" data import --format sumo-fcd "$out/merge.fcd.xml" --road merge --no-scene --out "$out/fcd.mcap")"
# pandas timed inside Python (its import and the interpreter's start left out), median of three.
pandas_s=$(.venv/bin/python -c '
import statistics, sys, time, pandas
runs = []
for _ in range(3):
    start = time.perf_counter(); pandas.read_csv(sys.argv[1]); runs.append(time.perf_counter() - start)
print(statistics.median(runs))' "$out/merge.csv")
report "pandas $(.venv/bin/python -c 'import pandas; print(pandas.__version__)') read_csv (parsing only)" "$pandas_s"
