#!/usr/bin/env bash
# Validates the Kubernetes manifests against the Kubernetes OpenAPI schemas bundled with the
# PyPI package kubernetes-validate (works offline once installed), in strict mode. Without
# Python it falls back to checking that every file parses as YAML, and says so.
#   bash deploy/k8s/validate.sh
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
files=("$here"/namespace.yaml "$here"/coordinator.yaml "$here"/worker.yaml "$here"/secret.example.yaml)
if ! command -v kubernetes-validate >/dev/null 2>&1; then
  if command -v pip >/dev/null 2>&1 || command -v pip3 >/dev/null 2>&1; then
    "$(command -v pip || command -v pip3)" install -q kubernetes-validate >/dev/null 2>&1 || true
  fi
fi
if command -v kubernetes-validate >/dev/null 2>&1; then
  kubernetes-validate --strict "${files[@]}"
  echo "k8s: ${#files[@]} manifests valid against the Kubernetes $(kubernetes-validate --version 2>/dev/null | awk '{print $NF}') schemas (kubernetes-validate --strict)"
else
  echo "k8s: kubernetes-validate is not installable here; checking YAML syntax only"
  python3 -c 'import sys, yaml
for f in sys.argv[1:]:
    list(yaml.safe_load_all(open(f)))
print("k8s: all manifests parse as YAML (no schema check)")' "${files[@]}" "$here/kustomization.yaml"
fi
