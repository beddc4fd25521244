#!/usr/bin/env bash
# Import throughput: rows per second of `cusgail data import` (parse, resample,
# derive, map onto the road, write the data set) and of its parsing stage alone,
# beside pandas' read_csv of the same NGSIM CSV (parsing alone, timed inside
# Python), and of the SUMO FCD import beside Python's streamed XML parser
# (xml.etree.iterparse) reading the same FCD. The files are
# local mode's default training data (10 minutes of the merge segment)
# exported by `cusgail data export`. Usage: scripts/bench-import.sh
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The test suite's build (scripts/test.sh): one build serves both.
cargo build --workspace --release --locked --bins --tests
cli=target/release/cusgail
out=out/bench-import
mkdir -p "$out"
source=out/local/data/merge-expert.mcap
[ -s "$source" ] || "$cli" data generate --scenario merge --minutes 10 --seed 1 --no-scene --out "$source" > /dev/null
"$cli" data export --format ngsim "$source" --out "$out/merge.csv" > /dev/null
"$cli" data export --format sumo-fcd "$source" --out "$out/merge.fcd.xml" > /dev/null
rows=$(( $(wc -l < "$out/merge.csv") - 1 ))
# Three runs of the import "$@": the medians of the whole run's wall-clock
# time and of its parsing stage (the import's own log line), in seconds.
median_s() {
    local runs=() parses=()
    for _ in 1 2 3; do
        local start=$(date +%s.%N)
        local log=$("$@" 2>&1 > /dev/null)
        runs+=("$(echo "$(date +%s.%N) - $start" | bc)")
        parses+=("$(sed -n 's/.*parsed in \([0-9.]*\) s.*/\1/p' <<<"$log")")
    done
    echo "$(printf '%s\n' "${runs[@]}" | sort -n | sed -n 2p) $(printf '%s\n' "${parses[@]}" | sort -n | sed -n 2p)"
}
report() { printf '%-52s %8.2f s  %10.0f rows/s\n' "$1" "$2" "$(echo "$rows / $2" | bc -l)"; }
echo "$rows rows ($(du -h "$out/merge.csv" | cut -f1) CSV, $(du -h "$out/merge.fcd.xml" | cut -f1) FCD), $(nproc) cores"
read -r ngsim ngsim_parse <<<"$(median_s "$cli" data import --format ngsim "$out/merge.csv" --road merge --no-scene --out "$out/ngsim.mcap")"
read -r fcd fcd_parse <<<"$(median_s "$cli" data import --format sumo-fcd "$out/merge.fcd.xml" --road merge --no-scene --out "$out/fcd.mcap")"
report "cusgail data import --format ngsim" "$ngsim"
report "  of which parsing the CSV into tracks" "$ngsim_parse"
report "cusgail data import --format sumo-fcd" "$fcd"
report "  of which parsing the XML into tracks (streamed)" "$fcd_parse"
# pandas timed inside Python (its import and the interpreter's start left out), median of three.
pandas_s=$(.venv/bin/python -c '
import statistics, sys, time, pandas
runs = []
for _ in range(3):
    start = time.perf_counter(); pandas.read_csv(sys.argv[1]); runs.append(time.perf_counter() - start)
print(statistics.median(runs))' "$out/merge.csv")
report "pandas $(.venv/bin/python -c 'import pandas; print(pandas.__version__)') read_csv (parsing only)" "$pandas_s"
# The FCD's peer: Python's streamed XML parser (expat, in C) keeping each
# vehicle's x, y and angle, as the import's parsing stage does.
iterparse_s=$(.venv/bin/python -c '
import statistics, sys, time
import xml.etree.ElementTree as ET
runs = []
for _ in range(3):
    start = time.perf_counter()
    tracks = {}
    for _, element in ET.iterparse(sys.argv[1]):
        if element.tag == "vehicle":
            a = element.attrib
            tracks.setdefault(a["id"], []).append((float(a["x"]), float(a["y"]), float(a["angle"])))
        elif element.tag == "timestep":
            element.clear()
    runs.append(time.perf_counter() - start)
print(statistics.median(runs))' "$out/merge.fcd.xml")
report "Python xml.etree iterparse of the FCD (x, y, angle)" "$iterparse_s"
