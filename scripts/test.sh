#!/usr/bin/env bash
# The whole test suite: unit tests of every crate, the process-level tests in
# tests/ (they start the real binaries), and the doc tests. Sets up first.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The process-level tests in tests/ start every package's binaries, which
# `cargo test` builds only for their own package: build them all first
# (same profile, so nothing is compiled twice).
cargo build --workspace --release --locked --bins
cargo test --workspace --release --locked
