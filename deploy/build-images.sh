#!/usr/bin/env bash
# Builds driving-coordinator:latest and driving-worker:latest.
#
#   bash deploy/build-images.sh            full multi-stage build (deploy/Dockerfile) on the local
#                                          base images (made first when missing)
#   bash deploy/build-images.sh --host     copy this machine's release binaries onto the local
#                                          base image (deploy/Dockerfile.host): seconds, no compile
#   bash deploy/build-images.sh --public   multi-stage build on the public rust/debian images
#                                          (needs a registry)
#
# Environment: SUITE (local base suite), TARGET_DIR (for --host; default $CARGO_TARGET_DIR or
# target), BUILD=0 (--host: skip the cargo build of the binaries), TAG (latest),
# CPU_SHARES (full build: docker's relative CPU weight, 1024; lower it on a shared machine).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
mode=${1:-full}
TAG=${TAG:-latest}
if [ -z "${SUITE:-}" ]; then
  SUITE=bookworm
  if [ -r /etc/os-release ]; then
    # shellcheck disable=SC1091
    . /etc/os-release
    if [ "${ID:-}" = debian ] && [ -n "${VERSION_CODENAME:-}" ]; then SUITE=$VERSION_CODENAME; fi
  fi
fi
export SUITE

# The sources as a build context on stdin: tracked and untracked-but-not-ignored files only, so
# no target dir or .git is sent (works with the legacy builder and with BuildKit alike).
source_context() {
  (cd "$root" && git ls-files -z -co --exclude-standard \
    | while IFS= read -r -d '' f; do [ -f "$f" ] && printf '%s\0' "$f"; done \
    | tar -c --null -T -)
}

case "$mode" in
  full|"")
    bash "$here/make-base-image.sh"
    for t in coordinator worker; do
      docker build -q -f deploy/Dockerfile --target "$t" --cpu-shares "${CPU_SHARES:-1024}" \
        --build-arg "BUILDER_IMAGE=driving-builder:$SUITE" \
        --build-arg "RUNTIME_IMAGE=driving-base:$SUITE" \
        -t "driving-$t:$TAG" - < <(source_context) >/dev/null
      echo "built driving-$t:$TAG (deploy/Dockerfile)"
    done
    ;;
  --public)
    for t in coordinator worker; do
      docker build -q -f deploy/Dockerfile --target "$t" -t "driving-$t:$TAG" - < <(source_context) >/dev/null
      echo "built driving-$t:$TAG (deploy/Dockerfile, public bases)"
    done
    ;;
  --host)
    bash "$here/make-base-image.sh" --runtime-only
    target=${TARGET_DIR:-${CARGO_TARGET_DIR:-$root/target}}
    if [ "${BUILD:-1}" = 1 ] && command -v cargo >/dev/null; then
      (cd "$root" && CARGO_TARGET_DIR=$target cargo build --release -q -p coordinator -p worker -p model)
    fi
    ctx=$(mktemp -d /tmp/driving-host-ctx.XXXXXX)
    trap 'rm -rf "$ctx"' EXIT
    for b in coordinator worker pipeline model; do
      if [ -x "$target/release/$b" ]; then cp "$target/release/$b" "$ctx/"; fi
    done
    chmod 755 "$ctx" "$ctx"/*
    [ -x "$ctx/coordinator" ] || { echo "no $target/release/coordinator: cargo build --release -p coordinator first" >&2; exit 1; }
    for t in coordinator worker; do
      docker build -q -f "$here/Dockerfile.host" --target "$t" \
        --build-arg "RUNTIME_IMAGE=driving-base:$SUITE" -t "driving-$t:$TAG" "$ctx" >/dev/null
      echo "built driving-$t:$TAG from $(ls "$ctx" | tr '\n' ' ')(deploy/Dockerfile.host)"
    done
    ;;
  *) echo "usage: $0 [--host|--public]" >&2; exit 2 ;;
esac
