#!/usr/bin/env bash
# The docker-compose demo: build the images, prepare a small bundle in the run volume if there
# is none, bring up one coordinator and N driving workers, run a short evolution to the end,
# print its table, evaluate the evolved controller on CoRL2017 spread over N eval-workers and
# print the paper's table, then the wall time of each stage, and tear the stack down.
#
#   bash deploy/demo.sh                 full multi-stage image build (deploy/Dockerfile)
#   bash deploy/demo.sh --host          images from this machine's release binaries (fast)
#   WORKERS=4 GENERATIONS=5 bash deploy/demo.sh --host
#   bash deploy/demo.sh --host --clean  also delete the run volume at the end
#   COORDINATOR_IMAGE=driving-coordinator:full WORKER_IMAGE=driving-worker:full \
#     bash deploy/demo.sh --no-build      images already built (any tag)
#
# Environment: WORKERS (2), GENERATIONS (3), POPULATION (8), EPISODES (2), GRPC_PORT (50051),
# METRICS_PORT (9100), TIMEOUT (seconds for the evolution, and again for the evaluation, 900),
# EVAL_CONDITIONS (all four), EVAL_BATCH (episodes per evaluation task, 10).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
build_mode=full
clean=0
for a in "$@"; do
  case "$a" in
    --host) build_mode=--host ;;
    --public) build_mode=--public ;;
    --clean) clean=1 ;;
    --no-build) build_mode=none ;;
    *) echo "usage: $0 [--host|--public|--no-build] [--clean]" >&2; exit 2 ;;
  esac
done
export WORKERS=${WORKERS:-2} GENERATIONS=${GENERATIONS:-3} POPULATION=${POPULATION:-8}
# The fitness the workers score: Town01's Straight poses in ClearNoon, 100 steps, eq. 1.
export OBJECTIVE=${OBJECTIVE:-'driving:{"town":"Town01","weathers":[1],"task":"Straight","max_steps":100,"sample_z":false,"reward":{"distance":1000.0,"speed":0.05,"offroad":2.0,"otherlane":2.0,"collision":0.0},"weight_decay":0.0}'}
export EPISODES=${EPISODES:-2} GRPC_PORT=${GRPC_PORT:-50051} METRICS_PORT=${METRICS_PORT:-9100}
TIMEOUT=${TIMEOUT:-900}
export TOKEN_ENV_FILE=${TOKEN_ENV_FILE:-$here/token.env}

if docker compose version >/dev/null 2>&1; then
  compose() { docker compose -p driving -f "$here/docker-compose.yml" "$@"; }
elif command -v docker-compose >/dev/null; then
  compose() { docker-compose -p driving -f "$here/docker-compose.yml" "$@"; }
else
  echo "demo: neither 'docker compose' nor docker-compose is installed" >&2; exit 1
fi
docker info >/dev/null 2>&1 || { echo "demo: no Docker engine answers 'docker info'" >&2; exit 1; }

declare -a stage_names=() stage_secs=()
stage() { # stage NAME COMMAND...: runs it and records its wall time
  local name=$1; shift
  local t0; t0=$(date +%s.%N)
  echo "== $name"
  "$@"
  stage_names+=("$name")
  stage_secs+=("$(awk -v a="$t0" -v b="$(date +%s.%N)" "BEGIN{print b-a}")")
}

teardown() {
  echo "== teardown"
  if [ "$clean" = 1 ]; then compose --profile evaluate down -v --remove-orphans >/dev/null 2>&1 || true
  else compose --profile evaluate down --remove-orphans >/dev/null 2>&1 || true; fi
}
trap teardown EXIT

if [ ! -s "$TOKEN_ENV_FILE" ]; then
  (umask 077; echo "COORDINATOR_TOKEN=$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')" >"$TOKEN_ENV_FILE")
  echo "wrote a fresh token to $TOKEN_ENV_FILE"
fi

images() {
  if [ "$build_mode" = none ]; then
    echo "  using ${COORDINATOR_IMAGE:-driving-coordinator:latest} and ${WORKER_IMAGE:-driving-worker:latest} as they are"
  else
    bash "$here/build-images.sh" "$build_mode" 2>&1 | { grep -v -e DEPRECATED -e buildx -e '^$' || true; }
  fi
}

# One-shot commands in the worker image with the run volume mounted.
in_volume() { compose run --rm --no-deps -T tools "$@" 2> >(grep -v '^Creating driving_tools_run' >&2); }

bundle() {
  if in_volume sh -c 'test -f /data/bundle/manifest.json' 2>/dev/null; then
    echo "the run volume already holds a bundle"
  else
    # An untrained bundle (seeded weights) of the tiny preset's shapes: 64x64 frames, z 16,
    # LSTM 32. `pipeline tiny --dir /data/tiny` trains a real one the same size.
    in_volume model init-bundle --out /data/bundle --image-size 64 --latent 16 \
      --channels 8,16,32,64 --hidden 32 --seed 1 >/dev/null
  fi
  local info; info=$(in_volume model inspect /data/bundle)
  echo "$info" | sed 's/^/  /'
  DIMENSION=$(echo "$info" | awk '/^controller_params/ {print $2}')
  export DIMENSION
  # A fresh evolution each demo: drop the last one's checkpoint and history.
  in_volume sh -c 'rm -rf /data/evolution && mkdir -p /data/evolution'
}

evolution() {
  compose up -d --scale "worker=$WORKERS" >/dev/null 2>&1 || compose up -d --scale "worker=$WORKERS"
  local cid; cid=$(compose ps -q coordinator)
  echo "  coordinator $(echo "$cid" | cut -c1-12), $WORKERS workers; gRPC 127.0.0.1:$GRPC_PORT, metrics http://127.0.0.1:$METRICS_PORT/metrics"
  local code
  code=$(timeout "$TIMEOUT" docker wait "$cid") || { echo "demo: the evolution did not end within $TIMEOUT s" >&2; compose logs --tail 30 >&2; exit 1; }
  compose logs --no-color coordinator 2>/dev/null | grep -E 'finished:' | tail -1 | sed 's/\x1b\[[0-9;]*m//g; s/^/  /'
  [ "$code" = 0 ] || { echo "demo: the coordinator exited with $code" >&2; compose logs --tail 30 >&2; exit 1; }
}

results() {
  echo
  echo "Results (best, median and worst return of each generation; larger is better):"
  echo
  echo "| generation | evaluations | best | median | worst | best ever | sigma | seconds |"
  echo "|---|---|---|---|---|---|---|---|"
  in_volume cat /data/evolution/history.jsonl | while read -r line; do
    if command -v jq >/dev/null; then
      echo "$line" | jq -r '"| \(.generation) | \(.evaluations) | \(.best*100|round/100) | \(.median*100|round/100) | \(.worst*100|round/100) | \(.best_ever*100|round/100) | \(.sigma*1000|round/1000) | \(.seconds*10|round/10) |"'
    else
      echo "$line"
    fi
  done
  echo
}

evaluation() {
  compose --profile evaluate up -d --scale "eval-worker=$WORKERS" evaluator eval-worker >/dev/null 2>&1 \
    || compose --profile evaluate up -d --scale "eval-worker=$WORKERS" evaluator eval-worker
  local cid; cid=$(compose --profile evaluate ps -q evaluator)
  echo "  evaluator $(echo "$cid" | cut -c1-12), $WORKERS eval-workers"
  local code
  code=$(timeout "$TIMEOUT" docker wait "$cid") || { echo "demo: the evaluation did not end within $TIMEOUT s" >&2; compose --profile evaluate logs --tail 30 >&2; exit 1; }
  [ "$code" = 0 ] || { echo "demo: the evaluator exited with $code" >&2; compose --profile evaluate logs --tail 30 >&2; exit 1; }
  echo
  echo "CoRL2017 Straight, the evolved controller (the evolution's final mean), driven by the eval-workers:"
  echo
  in_volume sed -n '/^## Success rate/,/^## Per task/p' /data/report/results.md | sed '1d;$d'
}

t_all=$(date +%s.%N)
stage images images
stage bundle bundle
stage evolution evolution
stage results results
stage evaluation evaluation
teardown
trap - EXIT
echo
echo "Wall time of each stage:"
for i in "${!stage_names[@]}"; do
  printf '  %-10s %8.1f s\n' "${stage_names[$i]}" "${stage_secs[$i]}"
done
printf "  %-10s %8.1f s\n" total "$(awk -v a="$t_all" -v b="$(date +%s.%N)" "BEGIN{print b-a}")"
