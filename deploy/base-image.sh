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
# The Debian mirror: CUSGAIL_DEBIAN_MIRROR, else the first one this machine's
# apt uses (deb822 `URIs:` or a one-line `deb` entry).
mirror=${CUSGAIL_DEBIAN_MIRROR:-$(
    { grep -hs '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}'
      grep -hs '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list | awk '{print $2}'; } |
        grep -v -- '-security' | head -n 1 || true
)}
[ -n "$mirror" ] || { echo "no Debian mirror: set CUSGAIL_DEBIAN_MIRROR (e.g. http://deb.debian.org/debian)" >&2; exit 1; }
echo "debootstrap from $mirror" >&2
# The binaries are built on Debian 12 (bookworm), so the image matches its glibc.
debootstrap --variant=minbase --include=ca-certificates bookworm "$root" "$mirror" >/dev/null
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
tar -C "$root" -c . | docker import - "$image" >/dev/null
echo "built $image"
