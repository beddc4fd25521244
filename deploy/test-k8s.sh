#!/usr/bin/env bash
# The Kubernetes manifests, offline: deploy/k8s/base and the GPU overlay
# rendered by kustomize (kubectl's), with the ConfigMap and Secret the README
# creates, validated strictly against the Kubernetes schemas
# (kubernetes-validate, from .venv). Without kubectl only the base files are
# validated, and it says so. Run by scripts/test.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
validate=.venv/bin/kubernetes-validate
[ -x "$validate" ] || { echo "test-k8s: $validate is missing: run scripts/setup.sh" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
if command -v kubectl >/dev/null; then
    kubectl kustomize deploy/k8s/base > "$out/base.yaml"
    kubectl kustomize deploy/k8s/gpu > "$out/gpu.yaml"
    grep -q -- '--devices=cuda:0' "$out/gpu.yaml" && grep -q 'nvidia.com/gpu: 1' "$out/gpu.yaml" ||
        { echo "test-k8s: the GPU overlay gives the learner no GPU" >&2; exit 1; }
    echo test-token > "$out/token"
    kubectl -n cusgail create configmap cusgail-config --from-file=experiment.toml=deploy/ps-gail.toml \
        --from-file=deploy/replay.toml --from-file=deploy/expert-data.sh --dry-run=client -o yaml > "$out/config.yaml"
    kubectl -n cusgail create secret generic cusgail-token --from-file=token="$out/token" \
        --dry-run=client -o yaml > "$out/secret.yaml"
    files=("$out"/base.yaml "$out"/gpu.yaml "$out"/config.yaml "$out"/secret.yaml)
else
    echo "test-k8s: no kubectl here: validating deploy/k8s/base's manifests alone, not the rendered overlay"
    files=(deploy/k8s/base/replay.yaml deploy/k8s/base/learner.yaml deploy/k8s/base/actor.yaml)
fi
"$validate" --strict --quiet "${files[@]}"
echo "test-k8s: ${#files[@]} files valid against the Kubernetes $("$validate" --version | awk '{print $NF}') schemas"
