# One coordinator and N driving workers on a private network:
#
#   docker compose -p driving -f deploy/docker-compose.yml up -d --scale worker=4
#   (or docker-compose 1.29, the same arguments)
#
# deploy/demo.sh builds the images, prepares a bundle in the run volume and runs an evolution
# end to end (the quick experiment's through docker-compose.run-config.yml, or with --smoke
# the short run of the flags below). The token comes from an env file (TOKEN_ENV_FILE, default
# deploy/token.env with a line COORDINATOR_TOKEN=...); the gRPC port and the operator's page
# (with its JSON and the metrics) are published on 127.0.0.1 only. The run directory (bundle,
# checkpoint, history, plot) is the named volume `rundir`, mounted at /data.
#
# The evolution's settings are variables (defaults: the demo's small run; OBJECTIVE has none,
# deploy/demo.sh sets it):
#   OBJECTIVE, DIMENSION (the bundle's controller parameters), POPULATION, GENERATIONS,
#   EPISODES, BUNDLE (/data/bundle), EVOLUTION (/data/evolution: checkpoint, history, best,
#   report), GRPC_PORT, PAGE_PORT, EVAL_PAGE_PORT, COORDINATOR_IMAGE, WORKER_IMAGE.
services:
  coordinator:
    image: ${COORDINATOR_IMAGE:-driving-coordinator:latest}
    env_file: [ "${TOKEN_ENV_FILE:-token.env}" ]
    command:
      - serve
      - --listen=0.0.0.0:50051
      # The operator's page at /, its JSON at /api/status, Prometheus metrics at /metrics.
      - --http-listen=0.0.0.0:9100
      # The fitness as typed data (worker::fitness::DrivingConfig in JSON); deploy/demo.sh sets it.
      # (Empty, the coordinator refuses to start; docker-compose.run-config.yml replaces these
      # flags with a run-config file.)
      - --objective=${OBJECTIVE:-}
      - --dimension=${DIMENSION:-147}
      - --population=${POPULATION:-8}
      - --max-generations=${GENERATIONS:-3}
      - --episodes=${EPISODES:-2}
      - --selection=paper
      - --maximize
      - --sigma0=0.5
      - --bundle=${BUNDLE:-/data/bundle}
      - --checkpoint=${EVOLUTION:-/data/evolution}/checkpoint.json
      - --history=${EVOLUTION:-/data/evolution}/history.jsonl
      - --plot=${EVOLUTION:-/data/evolution}/fitness.png
      - --best=${EVOLUTION:-/data/evolution}/best.json
      - --lease-seconds=${LEASE_SECONDS:-120}
    volumes:
      - rundir:/data
    ports:
      - "127.0.0.1:${GRPC_PORT:-50051}:50051"
      - "127.0.0.1:${PAGE_PORT:-9100}:9100"
    networks: [ evolution ]
    restart: "no"
    stop_grace_period: 30s

  worker:
    image: ${WORKER_IMAGE:-driving-worker:latest}
    env_file: [ "${TOKEN_ENV_FILE:-token.env}" ]
    environment:
      COORDINATOR_URL: http://coordinator:50051
    # Fetches the coordinator's bundle (verified by its SHA-256) into the container's home,
    # so the workers stay stateless and can be scaled freely.
    command: [ "run", "--connect", "http://coordinator:50051", "--bundle-cache", "/home/app/bundle", "--threads", "1" ]
    depends_on:
      coordinator:
        condition: service_healthy
    networks: [ evolution ]
    # Exit 0 = the run finished; a failure (e.g. the coordinator restarting) starts it again.
    restart: on-failure
    cpus: 1.0

  # The CoRL2017 evaluation of the evolved controller, spread over eval-workers (profile
  # `evaluate`; deploy/demo.sh starts it once the evolution has ended):
  #   docker compose -p driving -f deploy/docker-compose.yml --profile evaluate up -d --scale eval-worker=4
  evaluator:
    image: ${WORKER_IMAGE:-driving-worker:latest}
    profiles: [ "evaluate" ]
    env_file: [ "${TOKEN_ENV_FILE:-token.env}" ]
    command:
      - evaluate
      - --bundle=${BUNDLE:-/data/bundle}
      - --controller=${EVOLUTION:-/data/evolution}/best.json
      - --serve=0.0.0.0:50052
      # Episodes done per task and condition, success so far, the workers.
      - --http-listen=0.0.0.0:9101
      - --batch=${EVAL_BATCH:-10}
      - --conditions=${EVAL_CONDITIONS:-training,new-weather,new-town,new-town-weather}
      - --out=${EVOLUTION:-/data/evolution}/report
    volumes:
      - rundir:/data
    ports:
      - "127.0.0.1:${EVAL_PAGE_PORT:-9101}:9101"
    networks: [ evolution ]
    restart: "no"

  eval-worker:
    image: ${WORKER_IMAGE:-driving-worker:latest}
    profiles: [ "evaluate" ]
    env_file: [ "${TOKEN_ENV_FILE:-token.env}" ]
    # Retries with backoff until the evaluator listens; exits 0 when the batch is done.
    command: [ "run", "--connect", "http://evaluator:50052", "--bundle-cache", "/home/app/bundle", "--threads", "1" ]
    depends_on: [ evaluator ]
    networks: [ evolution ]
    restart: on-failure
    cpus: 1.0

  # One-shot commands on the run volume (bundle preparation, reading results):
  #   docker compose -p driving -f deploy/docker-compose.yml run --rm tools model inspect /data/bundle
  tools:
    image: ${WORKER_IMAGE:-driving-worker:latest}
    profiles: [ "tools" ]
    entrypoint: [ "sh", "-c", 'exec "$$@"', "tools" ]
    # The worker image's check asks a coordinator; a one-shot command has none.
    healthcheck: { disable: true }
    volumes:
      - rundir:/data
    network_mode: none

volumes:
  rundir: {}

networks:
  evolution:
    driver: bridge
