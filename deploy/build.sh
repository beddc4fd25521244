#!/usr/bin/env bash
# Builds the images `cusgail:local` (replay, actors, the CLI) and
# `cusgail-learner:local` (plus the learner and the libraries it links):
# release binaries of the whole workspace, the local base image, then the
# images. Writes deploy/token (the bearer token the services share, mounted
# into the containers as a secret file, never put into an image) and
# deploy/tls (certificates for the two-host layout) if missing.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
# CUSGAIL_BUILD_WITH_TESTS=1 (.ci/run, after scripts/test.sh) builds as
# scripts/test.sh does, with the tests: cargo then resolves the features as
# that build did and reuses its binaries instead of compiling the workspace
# again without the dev-dependencies' features.
case "${CUSGAIL_BUILD_WITH_TESTS:-}" in
    "") cargo build --release --locked --workspace --bins ;;
    1) cargo build --release --locked --workspace --bins --tests ;;
    *) echo "CUSGAIL_BUILD_WITH_TESTS=$CUSGAIL_BUILD_WITH_TESTS: must be 1 or unset" >&2; exit 1 ;;
esac
stage=target/deploy
rm -rf "$stage" && mkdir -p "$stage/bin" "$stage/libtorch"
cp target/release/cusgail target/release/cusgail-replay target/release/cusgail-actor target/release/cusgail-learner "$stage/bin/"
# Every shared library the learner resolves from PyTorch's wheel (.venv), and
# cuDNN's siblings, which it opens at run time and ldd cannot see.
ldd target/release/cusgail-learner | awk '$3 ~ /\.venv/ {print $3}' | while read -r lib; do
    cp -L "$lib" "$stage/libtorch/"
done
cudnn=$(.venv/bin/python -c 'import nvidia.cudnn, os; print(os.path.join(list(nvidia.cudnn.__path__)[0], "lib"))')
cp -L "$cudnn"/libcudnn*.so.* "$stage/libtorch/"
echo "learner libraries: $(du -sh "$stage/libtorch" | cut -f1)"
deploy/base-image.sh
# The runtime image needs the three binaries alone: its build context is
# just those (a tar on stdin), not the staged libtorch's gigabytes, which
# the legacy builder would send again for each image.
tar -c deploy/Dockerfile target/deploy/bin/cusgail target/deploy/bin/cusgail-replay target/deploy/bin/cusgail-actor |
    docker build -q -f deploy/Dockerfile --target runtime -t cusgail:local - >/dev/null
docker build -q -f deploy/Dockerfile --target learner -t cusgail-learner:local . >/dev/null
# Readable by the unprivileged service user in the containers: the token
# guards the network, the host's users are trusted.
[ -s deploy/token ] || { head -c 24 /dev/urandom | base64 > deploy/token; chmod 644 deploy/token; }
# TLS for docker-compose.two-hosts.yml: a CA of the cluster's own and a
# server certificate for replay and the learner (the key readable by the
# containers' user, like the token; the CA's key stays the owner's).
if [ ! -s deploy/tls/server.pem ]; then
    target/release/cusgail tls make-ca --out deploy/tls --names replay,learner,localhost,127.0.0.1 >/dev/null
    chmod 644 deploy/tls/server-key.pem
fi
docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E '^cusgail(-learner)?:local '
