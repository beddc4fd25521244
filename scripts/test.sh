#!/usr/bin/env bash
# The whole test suite: unit tests of every crate, the process-level tests in
# tests/ (they start the real binaries), the doc tests, and the Kubernetes
# manifests. Sets up first.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# The process-level tests in tests/ start every package's binaries, which
# `cargo test` builds only for their own package: build them all first,
# with the tests in the same command, so that cargo resolves the features
# with the dev-dependencies for the binaries too (a build of the binaries
# alone resolves fewer, and `cargo test` then compiled the workspace a
# second time) and `cargo test` compiles nothing more.
cargo build --workspace --release --locked --bins --tests
cargo test --workspace --release --locked
# The Kubernetes manifests against the Kubernetes schemas (offline).
deploy/test-k8s.sh
