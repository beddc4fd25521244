#!/usr/bin/env bash
# Builds the `cusgail:local` image: release binaries, the local base image,
# then the image itself; writes deploy/token (the bearer token the services
# share) if it is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked --bin cusgail --bin cusgail-replay
deploy/base-image.sh
docker build -q -f deploy/Dockerfile -t cusgail:local . >/dev/null
# Readable by the unprivileged service user in the containers: the token
# guards the network, the host's users are trusted.
[ -s deploy/token ] || { head -c 24 /dev/urandom | base64 > deploy/token; chmod 644 deploy/token; }
echo "built cusgail:local"
