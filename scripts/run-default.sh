#!/usr/bin/env bash
# The main job: local mode on the default experiment (PS-GAIL,
# experiments/ps-gail.toml) — generates the expert data of the training and
# test segments if missing, trains with replay, learner and 2 actors on this
# host, and ends with the evaluation table on the test segment. Sets up
# first. Extra arguments go to `cusgail local` (e.g. --actors 1).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo build --release --locked --bins --workspace
exec target/release/cusgail local "$@"
