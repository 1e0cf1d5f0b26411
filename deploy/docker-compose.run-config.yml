# An override of docker-compose.yml: the coordinator serves a run configuration file, as
# `pipeline EXPERIMENT --serve-command` writes it (the evolution of that experiment, same seeds,
# same result as the pipeline on one machine), instead of the flags there. deploy/demo.sh uses
# it for the quick experiment:
#
#   docker compose -p driving -f deploy/docker-compose.yml -f deploy/docker-compose.run-config.yml up -d
#
# Variables: RUN_CONFIG (the file, in the run volume), BUNDLE, EVOLUTION (where the checkpoint,
# history, plot, best and report go).
services:
  coordinator:
    command:
      - serve
      - --listen=0.0.0.0:50051
      - --http-listen=0.0.0.0:9100
      - --run-config=${RUN_CONFIG:?set RUN_CONFIG to a run-config.json in the run volume}
      - --bundle=${BUNDLE:?set BUNDLE to the run's bundle in the run volume}
      - --checkpoint=${EVOLUTION:?set EVOLUTION}/checkpoint.json
      - --history=${EVOLUTION:?set EVOLUTION}/history.jsonl
      - --plot=${EVOLUTION:?set EVOLUTION}/fitness.png
      - --best=${EVOLUTION:?set EVOLUTION}/best.json
      - --lease-seconds=${LEASE_SECONDS:-120}
