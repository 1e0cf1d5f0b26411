#!/usr/bin/env bash
# Makes the local base images the Dockerfile builds on when no container registry is reachable:
#
#   driving-base:SUITE     a minimal Debian root file system (debootstrap --variant=minbase),
#                          docker-imported; the runtime base of the coordinator and worker images
#   driving-builder:SUITE  the same plus gcc/libc6-dev (the linker), this machine's Rust
#                          toolchain and its cargo registry cache, for offline in-container builds
#
# Usage: bash deploy/make-base-image.sh [--runtime-only] [--force]
# Environment: SUITE (default: this machine's Debian codename, else bookworm),
#              MIRROR (default http://deb.debian.org/debian).
# Needs root (debootstrap), a Docker engine, and a Debian mirror; installs debootstrap with
# apt-get when it is missing. Nothing is pulled from a container registry.
set -euo pipefail

runtime_only=0
force=0
for a in "$@"; do
  case "$a" in
    --runtime-only) runtime_only=1 ;;
    --force) force=1 ;;
    *) echo "unknown argument $a" >&2; exit 2 ;;
  esac
done

if [ -z "${SUITE:-}" ]; then
  SUITE=bookworm
  if [ -r /etc/os-release ]; then
    # shellcheck disable=SC1091
    . /etc/os-release
    if [ "${ID:-}" = debian ] && [ -n "${VERSION_CODENAME:-}" ]; then SUITE=$VERSION_CODENAME; fi
  fi
fi
MIRROR=${MIRROR:-http://deb.debian.org/debian}
BASE=driving-base:$SUITE
BUILDER=driving-builder:$SUITE
CACHE=/var/cache/driving-debootstrap/$SUITE

have() { docker image inspect "$1" >/dev/null 2>&1; }

if ! command -v debootstrap >/dev/null; then
  echo "installing debootstrap"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
fi
mkdir -p "$CACHE"

work=$(mktemp -d /tmp/driving-rootfs.XXXXXX)
cleanup() { rm -rf "$work"; }
trap cleanup EXIT

# Removes what a container never needs: docs, man pages, locales, apt lists and caches.
slim() {
  local r=$1
  rm -rf "$r"/usr/share/doc/* "$r"/usr/share/man/* "$r"/usr/share/info/* \
    "$r"/usr/share/locale/* "$r"/var/lib/apt/lists/* "$r"/var/cache/apt/*.bin \
    "$r"/var/cache/apt/archives/*.deb "$r"/var/log/*.log "$r"/tmp/* || true
}

# debootstrap SUITE into $1, with extra packages $2 (comma separated, may be empty).
bootstrap() {
  local root=$1 include=$2
  local args=(--variant=minbase --cache-dir="$CACHE")
  if [ -n "$include" ]; then args+=("--include=$include"); fi
  debootstrap "${args[@]}" "$SUITE" "$root" "$MIRROR" >"$root.log" 2>&1 || {
    tail -20 "$root.log" >&2
    exit 1
  }
}

if [ "$force" = 1 ] || ! have "$BASE"; then
  echo "debootstrap $SUITE (minbase) -> $BASE"
  bootstrap "$work/base" ""
  slim "$work/base"
  tar -C "$work/base" --numeric-owner -c . | docker import \
    -c 'ENV PATH=/usr/local/bin:/usr/bin:/bin:/usr/local/sbin:/usr/sbin:/sbin' \
    -c 'ENV LANG=C.UTF-8' -c 'CMD ["/bin/bash"]' \
    -m "debootstrap --variant=minbase $SUITE" - "$BASE" >/dev/null
  echo "made $BASE ($(docker image inspect -f '{{.Size}}' "$BASE" | awk '{printf "%.0f MB", $1/1e6}'))"
else
  echo "$BASE exists (--force to remake it)"
fi

if [ "$runtime_only" = 1 ]; then exit 0; fi

if [ "$force" = 1 ] || ! have "$BUILDER"; then
  sysroot=$(rustc --print sysroot)
  registry=${CARGO_HOME:-$HOME/.cargo}/registry
  [ -x "$sysroot/bin/cargo" ] || { echo "no cargo in $sysroot" >&2; exit 1; }
  [ -d "$registry" ] || { echo "no cargo registry cache at $registry: run cargo fetch first" >&2; exit 1; }
  echo "debootstrap $SUITE (minbase + gcc, libc6-dev) + Rust from $sysroot -> $BUILDER"
  bootstrap "$work/builder" "gcc,libc6-dev,ca-certificates"
  slim "$work/builder"
  mkdir -p "$work/builder/opt/rust" "$work/builder/opt/cargo"
  cp -a "$sysroot/." "$work/builder/opt/rust/"
  rm -rf "$work/builder/opt/rust/share/doc"
  # Only the downloaded crates (.crate files and their unpacked sources), not the index.
  cp -a "$registry" "$work/builder/opt/cargo/"
  tar -C "$work/builder" --numeric-owner -c . | docker import \
    -c 'ENV PATH=/opt/rust/bin:/usr/local/bin:/usr/bin:/bin:/usr/local/sbin:/usr/sbin:/sbin' \
    -c 'ENV CARGO_HOME=/opt/cargo' -c 'ENV CARGO_NET_OFFLINE=true' -c 'ENV LANG=C.UTF-8' \
    -c 'CMD ["/bin/bash"]' \
    -m "debootstrap --variant=minbase $SUITE + gcc + rust $(rustc --version | cut -d' ' -f2)" \
    - "$BUILDER" >/dev/null
  echo "made $BUILDER ($(docker image inspect -f '{{.Size}}' "$BUILDER" | awk '{printf "%.0f MB", $1/1e6}'))"
else
  echo "$BUILDER exists (--force to remake it)"
fi
