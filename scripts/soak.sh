#!/usr/bin/env bash
# Soak: local mode on the default experiment (experiments/ps-gail.toml with
# no iteration limit, its curriculum held at AGENTS controlled vehicles per
# simulation, default 20 = its last stage, so that a stage change is not
# read as growth) for MINUTES (default 60), sampling the resident memory
# and open file descriptors of local mode and every process under it once a
# minute, then stopping it with SIGINT as a user's Ctrl-C would. Writes
# OUT/samples.csv and OUT/soak.png, and prints each process's growth from
# minute 10 to the end (python/soak_report.py; the goal is at most 5 %).
#
#   scripts/soak.sh [MINUTES] [OUT] [AGENTS]     # default: 60 out/soak 20
set -euo pipefail
cd "$(dirname "$0")/.."
minutes=${1:-60}
out=${2:-out/soak}
agents=${3:-20}
[[ "$minutes" =~ ^[0-9]+$ ]] && [ "$minutes" -ge 11 ] || { echo "soak: MINUTES must be a whole number >= 11" >&2; exit 2; }
[[ "$agents" =~ ^[1-9][0-9]*$ ]] || { echo "soak: AGENTS must be a whole number >= 1" >&2; exit 2; }
scripts/setup.sh
cargo build --release --locked --bins --workspace
mkdir -p "$out"
config="$out/soak.toml"
sed -e 's/^name = "ps-gail"/name = "soak"/' -e 's/^iterations = 1200/iterations = 0/' \
    -e "s/^max_duration_s = 1500.0/max_duration_s = $(( (minutes + 5) * 60 )).0/" \
    -e "s/^agents = \[1, 5, 10, 20\]/agents = [$agents]/" \
    experiments/ps-gail.toml > "$config"
grep -q '^name = "soak"' "$config" && grep -q '^iterations = 0' "$config" && grep -q "^agents = \[$agents\]" "$config" \
    || { echo "soak: experiments/ps-gail.toml no longer has the lines this script edits" >&2; exit 1; }

target/release/cusgail local --config "$config" --out "$out/run" --seed 1 > "$out/local.log" 2>&1 &
local_pid=$!
trap 'kill -INT $local_pid 2>/dev/null || true' EXIT

# Every process under local mode, itself included.
tree() {
    local pid=$1 child
    echo "$pid"
    for child in $(cat /proc/"$pid"/task/*/children 2>/dev/null); do tree "$child"; done
}
echo "minute,pid,process,rss_kib,fds" > "$out/samples.csv"
for minute in $(seq 0 "$minutes"); do
    kill -0 "$local_pid" 2>/dev/null || { echo "soak: local mode ended early (see $out/local.log)" >&2; exit 1; }
    for pid in $(tree "$local_pid"); do
        name=$(cat /proc/"$pid"/comm 2>/dev/null) || continue
        rss=$(awk '/^VmRSS:/ {print $2}' /proc/"$pid"/status 2>/dev/null) || continue
        fds=$(ls /proc/"$pid"/fd 2>/dev/null | wc -l)
        echo "$minute,$pid,$name,$rss,$fds" >> "$out/samples.csv"
    done
    [ "$minute" -lt "$minutes" ] && sleep 60
done
kill -INT "$local_pid"
wait "$local_pid" || echo "soak: local mode exited with $? (see $out/local.log)" >&2
trap - EXIT
.venv/bin/python python/soak_report.py "$out/samples.csv" "$out/soak.png"
