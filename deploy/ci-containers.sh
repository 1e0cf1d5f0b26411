#!/usr/bin/env bash
# Container tests (CI): a worker's network is cut with `docker network disconnect` mid-run and
# restored; the run completes and ends in the same CMA-ES state, byte for byte (the final
# checkpoint files are compared), as a fault-free run of the same settings on the host. Also
# checks that the image runs as non-root and that its health check reports healthy.
#
#   bash deploy/ci-containers.sh      (BUILD=0: use $CARGO_TARGET_DIR/release/coordinator as is)
#
# Skips with a plain message (exit 0) when `docker info` does not answer. Images are made from
# the host's release binaries (deploy/build-images.sh --host), never compiled in a container.
# Every container, network and file it makes is removed on exit, also on failure. Traffic goes
# only to 127.0.0.1 and to containers on a private --internal network made here.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
if ! docker info >/dev/null 2>&1; then
  echo "container tests: SKIPPED (no Docker engine: 'docker info' does not answer)"
  exit 0
fi
t_start=$(date +%s)
target=${CARGO_TARGET_DIR:-$root/target}
if [ "${BUILD:-1}" = 1 ]; then
  (cd "$root" && CARGO_TARGET_DIR=$target cargo build --release -q -p coordinator)
fi
# Tagged :ci so that the demo's :latest images are left alone.
BUILD=0 TAG=ci TARGET_DIR=$target bash "$here/build-images.sh" --host 2>&1 \
  | { grep -v -e DEPRECATED -e buildx -e '^$' || true; } >&2
image=driving-coordinator:ci

id=pf$$
net=$id-net
dir=$(mktemp -d /tmp/driving-ci-containers.XXXXXX)
chmod 777 "$dir"
ref_pid=
cleanup() {
  local rc=$?
  if [ "$rc" != 0 ]; then
    for c in "$id-coord" "$id-w1" "$id-w2"; do
      echo "--- logs of $c" >&2; docker logs --tail 15 "$c" >&2 2>&1 || true
    done
  fi
  docker rm -f "$id-coord" "$id-w1" "$id-w2" >/dev/null 2>&1 || true
  docker network rm "$net" >/dev/null 2>&1 || true
  if [ -n "$ref_pid" ]; then kill "$ref_pid" 2>/dev/null || true; fi
  rm -rf "$dir"
  exit "$rc"
}
trap cleanup EXIT
fail() { echo "container tests: FAILED: $*" >&2; exit 1; }

run=(--objective sphere --dimension 8 --population 12 --max-generations 40 --seed 7 --x0 1.5 --sigma0 0.5)

# The fault-free reference, on the host (127.0.0.1, two in-process workers).
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])' 2>/dev/null || echo 50999)
"$target/release/coordinator" serve "${run[@]}" --listen "127.0.0.1:$port" \
  --checkpoint "$dir/reference.ckpt" --local-workers 2 >"$dir/reference.log" 2>&1 &
ref_pid=$!

token=$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')
docker network create --internal "$net" >/dev/null
docker run -d --name "$id-coord" --network "$net" -e "COORDINATOR_TOKEN=$token" -v "$dir:/data" \
  "$image" serve "${run[@]}" --listen 0.0.0.0:50051 --checkpoint /data/run.ckpt --lease-seconds 2 >/dev/null
for w in w1 w2; do
  docker run -d --name "$id-$w" --network "$net" -e "COORDINATOR_TOKEN=$token" \
    "$image" worker --connect "http://$id-coord:50051" --worker-id "$w" --delay-seconds 0.1 >/dev/null
done

uid=$(docker exec "$id-coord" id -u)
[ "$uid" != 0 ] || fail "the coordinator container runs as root"
generation() {
  docker exec "$id-coord" coordinator status --connect http://127.0.0.1:50051 --json 2>/dev/null \
    | sed -n 's/^ *"generation": *\([0-9]*\).*/\1/p'
}
deadline=$(( $(date +%s) + 30 ))
health=
until [ "$health" = healthy ]; do
  health=$(docker inspect -f '{{.State.Health.Status}}' "$id-coord" 2>/dev/null || echo gone)
  [ "$(date +%s)" -lt "$deadline" ] || fail "the coordinator's health check did not report healthy (last: $health)"
  sleep 0.5
done
until [ "$(generation)" -ge 3 ] 2>/dev/null; do
  [ "$(date +%s)" -lt "$deadline" ] || fail "the run did not reach generation 3"
  sleep 0.3
done
g0=$(generation)
docker network disconnect "$net" "$id-w1"
sleep 6   # three leases
g1=$(generation)
docker network connect "$net" "$id-w1"
echo "network cut of w1 at generation $g0 for 6 s; generation $g1 when restored"
[ "$g1" -ge $((g0 + 2)) ] || fail "the run waited for the cut-off worker ($g0 -> $g1)"

code=$(timeout 120 docker wait "$id-coord") || fail "the coordinator did not finish within 120 s"
[ "$code" = 0 ] || fail "the coordinator exited with $code"
for w in w1 w2; do
  code=$(timeout 60 docker wait "$id-$w") || fail "worker $w did not finish within 60 s"
  [ "$code" = 0 ] || fail "worker $w exited with $code"
done
wait "$ref_pid" || fail "the reference run failed: $(tail -3 "$dir/reference.log")"
ref_pid=
identical=false
if cmp -s "$dir/run.ckpt" "$dir/reference.ckpt"; then identical=true; fi
echo "uid_in_container $uid"
echo "health_check healthy"
echo "network_cut_survived true"
echo "final_state_identical $identical"
[ "$identical" = true ] || fail "the final checkpoint differs from the fault-free run's"
echo "container tests: passed in $(( $(date +%s) - t_start )) s"
