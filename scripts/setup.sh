#!/usr/bin/env bash
# Installs what Cusgail needs on a fresh Debian machine that has Rust:
# a C compiler (zstd and libtch are built from C/C++), Python's venv, a
# font for the study report's figures (fonts-dejavu-core), and the
# project's Python environment in .venv (python/requirements.txt: PyTorch,
# whose libtorch the learner links, official MCAP readers, TensorBoard, and
# SUMO for the benchmarks). Safe to run again: it does only what
# is missing. No protoc is needed (protox compiles the .proto files).
set -euo pipefail
cd "$(dirname "$0")/.."

say() { printf '\033[1msetup:\033[0m %s\n' "$*" >&2; }

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else
        say "need root to run: $*"; exit 1; fi
}

apt_missing=()
command -v cargo >/dev/null || { say "cargo not found: install Rust (https://rustup.rs) first"; exit 1; }
command -v cc >/dev/null || apt_missing+=(build-essential)
command -v python3 >/dev/null || apt_missing+=(python3)
if command -v python3 >/dev/null && ! python3 -c 'import ensurepip, venv' 2>/dev/null; then
    apt_missing+=(python3-venv)
fi
# The TrueType font `cusgail study` draws its figures' text with.
[ -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] || apt_missing+=(fonts-dejavu-core)
if [ ${#apt_missing[@]} -gt 0 ]; then
    say "installing Debian packages: ${apt_missing[*]}"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${apt_missing[@]}"
fi

stamp=.venv/.requirements.sha256
wanted=$(sha256sum python/requirements.txt | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$wanted" ]; then
    say "creating the Python environment in .venv (python/requirements.txt)"
    python3 -m venv .venv
    .venv/bin/python -m pip install --quiet --disable-pip-version-check -r python/requirements.txt
    echo "$wanted" > "$stamp"
fi
# The learner builds against the torch wheel's libtorch (.cargo/config.toml
# points LIBTORCH here; torch-sys checks the version).
torch_dir=$(.venv/bin/python -c 'import pathlib, torch; print(pathlib.Path(torch.__file__).parent)')
[ "$(readlink .venv/libtorch 2>/dev/null)" = "$torch_dir" ] || ln -sfn "$torch_dir" .venv/libtorch
say "ready"
