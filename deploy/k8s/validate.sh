#!/usr/bin/env bash
# Checks the manifests against Kubernetes' own schemas, strictly (unknown
# fields are errors), for a pinned Kubernetes version:
#   deploy/k8s/validate.sh            # needs kubernetes-validate (pip)
# The kustomization is rendered with `kubectl kustomize` where kubectl is
# installed (so the generated ConfigMap, Secret and image tags are checked
# too); without it, the resource files it lists are checked as they are.
set -euo pipefail
KUBERNETES_VERSION=1.31.0
here="$(cd "$(dirname "$0")" && pwd)"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
cp -r "$here"/. "$tmp/"
# The token is each user's own; a stand-in makes the Secret render.
[ -s "$tmp/token" ] || echo "validation-only" > "$tmp/token"
if command -v kubectl >/dev/null; then
    kubectl kustomize "$tmp" > "$tmp/rendered.yaml"
    files=("$tmp/rendered.yaml")
else
    echo "validate.sh: no kubectl; checking the listed resources without kustomize" >&2
    files=("$tmp/learner.yaml" "$tmp/grpc-actors.yaml")
fi
python3 -m kubernetes_validate --strict -k "$KUBERNETES_VERSION" "${files[@]}"
