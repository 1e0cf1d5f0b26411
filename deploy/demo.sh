#!/usr/bin/env bash
# The docker-compose demo. By default it shows the real thing: the quick experiment's bundle is
# made in a container (collect, train V and M: `pipeline quick --serve-command`), one
# coordinator and N driving workers run the quick experiment's evolution with the operator's
# page open, and the evolved controller is evaluated on CoRL2017 Straight, in all four
# conditions, over N eval-workers. The run is deterministic, so the table it prints is the one
# `cargo run --release --bin pipeline` prints on one machine. Then the wall time of each stage,
# and the stack is torn down. `--smoke` is the short run CI uses: an untrained bundle and three
# generations, to prove the plumbing.
#
#   bash deploy/demo.sh --host          images from this machine's release binaries (fast)
#   bash deploy/demo.sh                 full multi-stage image build first (deploy/Dockerfile)
#   bash deploy/demo.sh --host --bundle runs/quick    the models of a `pipeline` run here
#   bash deploy/demo.sh --host --smoke  the short run (about a minute)
#   bash deploy/demo.sh --host --clean  also delete the run volume at the end
#   bash deploy/demo.sh --host --screenshot page.png  a picture of the page mid-evolution
#   COORDINATOR_IMAGE=driving-coordinator:full WORKER_IMAGE=driving-worker:full \
#     bash deploy/demo.sh --no-build    images already built (any tag)
#
# Environment: WORKERS (2), GRPC_PORT (50051), PAGE_PORT (9100: the page, its JSON and the
# metrics), EVAL_PAGE_PORT (9101: the evaluation's page), TIMEOUT (seconds for the evolution,
# and again for the evaluation; 3600, --smoke 900), EVAL_BATCH (episodes per evaluation task,
# 10). With --smoke also GENERATIONS (3), POPULATION (8), EPISODES (2), EVAL_CONDITIONS (all).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
build_mode=full
clean=0
mode=quick
bundle_from=
screenshot=
usage="usage: $0 [--host|--public|--no-build] [--smoke] [--bundle RUN_DIR] [--screenshot FILE] [--clean]"
while [ $# -gt 0 ]; do
  case "$1" in
    --host) build_mode=--host ;;
    --public) build_mode=--public ;;
    --clean) clean=1 ;;
    --no-build) build_mode=none ;;
    --smoke) mode=smoke ;;
    --bundle) [ $# -ge 2 ] || { echo "$usage" >&2; exit 2; }; bundle_from=$2; shift ;;
    --screenshot) [ $# -ge 2 ] || { echo "$usage" >&2; exit 2; }; screenshot=$2; shift ;;
    *) echo "$usage" >&2; exit 2 ;;
  esac
  shift
done
if [ -n "$bundle_from" ]; then
  [ "$mode" = quick ] || { echo "demo: --bundle is for the quick run, not --smoke" >&2; exit 2; }
  [ -f "$bundle_from/bundle/manifest.json" ] || {
    echo "demo: $bundle_from/bundle/manifest.json not found: --bundle takes the run directory of \`pipeline\` (runs/quick)" >&2; exit 2; }
  bundle_from=$(cd "$bundle_from" && pwd)
fi
export WORKERS=${WORKERS:-2} GRPC_PORT=${GRPC_PORT:-50051} PAGE_PORT=${PAGE_PORT:-9100}
export EVAL_PAGE_PORT=${EVAL_PAGE_PORT:-9101}
if [ "$mode" = smoke ]; then
  export GENERATIONS=${GENERATIONS:-3} POPULATION=${POPULATION:-8} EPISODES=${EPISODES:-2}
  # The fitness the workers score: Town01's Straight poses in ClearNoon, 100 steps, eq. 1.
  export OBJECTIVE=${OBJECTIVE:-'driving:{"town":"Town01","weathers":[1],"tasks":["Straight"],"routes":"poses","max_steps":100,"sample_z":false,"reward":{"distance":1000.0,"speed":0.05,"offroad":2.0,"otherlane":2.0,"collision":0.0},"weight_decay":0.0}'}
  export BUNDLE=/data/bundle EVOLUTION=/data/evolution
  TIMEOUT=${TIMEOUT:-900}
  files=(-f "$here/docker-compose.yml")
else
  # The quick experiment's run directory in the volume; the evolution is the one
  # `pipeline quick --serve-command` writes (evolution-distributed/run-config.json).
  export BUNDLE=/data/quick/bundle EVOLUTION=/data/quick/evolution-distributed
  export RUN_CONFIG=$EVOLUTION/run-config.json
  TIMEOUT=${TIMEOUT:-3600}
  files=(-f "$here/docker-compose.yml" -f "$here/docker-compose.run-config.yml")
fi
export TOKEN_ENV_FILE=${TOKEN_ENV_FILE:-$here/token.env}

if docker compose version >/dev/null 2>&1; then
  compose() { docker compose -p driving "${files[@]}" "$@"; }
elif command -v docker-compose >/dev/null; then
  compose() { docker-compose -p driving "${files[@]}" "$@"; }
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
  if [ "$mode" = quick ]; then quick_bundle; else smoke_bundle; fi
}

# An untrained bundle (seeded weights) of the tiny preset's shapes: 64x64 frames, z 16, LSTM 32.
smoke_bundle() {
  if in_volume sh -c 'test -f /data/bundle/manifest.json' 2>/dev/null; then
    echo "the run volume already holds a bundle"
  else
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

# The quick experiment up to its evolution, in a container: the expert's data, V and M. A run
# volume that already holds them (an earlier demo) or --bundle skips what is done.
quick_bundle() {
  if [ -n "$bundle_from" ]; then
    # The run directory's stage records and models, not its data: the stages are done.
    # As root: the host's files need not be readable by the image's user, who then owns them.
    compose run --rm --no-deps -T -u 0 -v "$bundle_from:/from:ro" tools sh -c \
      'mkdir -p /data/quick && cd /from && cp -r bundle *.done experiment.toml run.json /data/quick/ && { cp subspace.json /data/quick/ 2>/dev/null || true; } && chown -R 10001:10001 /data/quick' \
      2> >(grep -v '^Creating driving_tools_run' >&2)
    echo "  copied the models of $bundle_from"
  fi
  in_volume pipeline quick --dir /data/quick --serve-command 2>&1 >/dev/null \
    | { grep --line-buffered -v -e '^$' || true; } | sed -u 's/^/  /'
  in_volume model inspect "$BUNDLE" | sed 's/^/  /'
  # A fresh evolution each demo: drop the last one's checkpoint, history and best.
  in_volume sh -c "cd $EVOLUTION && rm -f checkpoint.json history.jsonl history.csv fitness.png best.json"
}

# The page's JSON through the token, from the host: "generation G of N, W workers".
page_line() {
  local token; token=$(sed -n 's/^COORDINATOR_TOKEN=//p' "$TOKEN_ENV_FILE")
  # A poll, not a check: while the coordinator starts, the published port may answer with an
  # empty reply (curl's 52), which under `set -e -o pipefail` would end the demo.
  curl -sf -H "Authorization: Bearer $token" "http://127.0.0.1:$1/api/status" 2>/dev/null \
    | jq -r '"generation \(.run.generation) of \(.run.max_generations), \(.run.workers_connected) workers, \(.throughput.env_steps_per_second | floor) env steps/s, time to finish \(if .run.eta_seconds == null then "not known yet" else "\(.run.eta_seconds | floor) s" end)"' 2>/dev/null \
    || true
}

evolution() {
  compose up -d --scale "worker=$WORKERS" >/dev/null 2>&1 || compose up -d --scale "worker=$WORKERS"
  local cid; cid=$(compose ps -q coordinator)
  echo "  coordinator $(echo "$cid" | cut -c1-12), $WORKERS workers; gRPC 127.0.0.1:$GRPC_PORT"
  echo "  the page: http://127.0.0.1:$PAGE_PORT/ (its token is in $TOKEN_ENV_FILE); metrics at /metrics"
  local code shot_taken=0 t0; t0=$(date +%s)
  if command -v curl >/dev/null && command -v jq >/dev/null; then
    # A line from the page's JSON every 30 s while the coordinator runs.
    while [ "$(docker inspect -f '{{.State.Running}}' "$cid" 2>/dev/null)" = true ]; do
      [ $(( $(date +%s) - t0 )) -lt "$TIMEOUT" ] || break
      local line; line=$(page_line "$PAGE_PORT")
      [ -z "$line" ] || echo "  page: $line"
      if [ -n "$screenshot" ] && [ "$shot_taken" = 0 ] && [ -n "$line" ] && [[ "$line" != "generation 0 "* ]]; then
        sleep 5
        python3 "$here/screenshot.py" "http://127.0.0.1:$PAGE_PORT/" "$TOKEN_ENV_FILE" "$screenshot" \
          && echo "  screenshot of the page: $screenshot" || echo "  (no screenshot: $?)"
        shot_taken=1
      fi
      for _ in $(seq 30); do
        [ "$(docker inspect -f '{{.State.Running}}' "$cid" 2>/dev/null)" = true ] || break
        sleep 1
      done
    done
  fi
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
  in_volume cat "$EVOLUTION/history.jsonl" | while read -r line; do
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
  echo "  evaluator $(echo "$cid" | cut -c1-12), $WORKERS eval-workers; its page: http://127.0.0.1:$EVAL_PAGE_PORT/"
  local code
  code=$(timeout "$TIMEOUT" docker wait "$cid") || { echo "demo: the evaluation did not end within $TIMEOUT s" >&2; compose --profile evaluate logs --tail 30 >&2; exit 1; }
  [ "$code" = 0 ] || { echo "demo: the evaluator exited with $code" >&2; compose --profile evaluate logs --tail 30 >&2; exit 1; }
  echo
  echo "CoRL2017 Straight, the evolved controller (the evolution's final mean), driven by the eval-workers:"
  echo
  in_volume sed -n '/^## Success rate/,/^## Per task/p' "$EVOLUTION/report/results.md" | sed '1d;$d'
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
