#!/usr/bin/env bash
# Builds the local base image `cusgail/base:bookworm` from Debian's packages
# (debootstrap + docker import): no image registry is needed or used.
# Does nothing if the image exists; pass --force to rebuild.
set -euo pipefail
image=cusgail/base:bookworm
if [ "${1:-}" != "--force" ] && docker image inspect "$image" >/dev/null 2>&1; then
    echo "$image exists"; exit 0
fi
command -v debootstrap >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap; }
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
# The binaries are built on Debian 12 (bookworm), so the image matches its glibc.
debootstrap --variant=minbase --include=ca-certificates bookworm "$root" http://deb.debian.org/debian >/dev/null
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import - "$image" >/dev/null
echo "built $image"
