#!/usr/bin/env bash
# The whole test suite: unit tests of every crate, the process-level tests in
# tests/ (they start the real binaries), and the doc tests. Sets up first.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
cargo test --workspace --release --locked
