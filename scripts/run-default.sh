#!/usr/bin/env bash
# The main job: generate the default expert data set (10 minutes of the
# built-in training segment) and print its summary. Local training joins this
# script when it lands. Sets up first.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
mkdir -p out
cargo run --release --locked --bin cusgail -- data generate --scenario merge --minutes 10 --seed 1 --out out/merge-expert.mcap
cargo run --release --locked --bin cusgail -- data info out/merge-expert.mcap
echo "Open out/merge-expert.mcap in Foxglove (3D panel, topic /foxglove/scene) to watch the traffic."
