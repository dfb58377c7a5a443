# A herd cluster on one Docker host: one learner and N actors training CartPole.
#
#   cd deploy
#   docker compose up                      # or: docker-compose up (Compose 1.27+)
#   docker compose up -d --scale actor=4   # more actors
#   docker compose logs -f learner         # `progress` lines: env steps, SPS, mean return
#   docker compose down                    # stop (add -v to delete the run's volume too)
#
# The image (herd:latest) is built from source by `docker compose build` / the first `up`
# (deploy/Dockerfile, target runtime), or from host-built static binaries with
# deploy/build-image.sh. Everything a test or a user may want to change is a variable:
#   HERD_IMAGE         image to run (herd:latest)
#   HERD_CONFIG_DIR    host directory mounted read-only on /etc/herd (../configs)
#   HERD_CONFIG        config file in it (cartpole-impala.toml)
#   HERD_PUBLISH_ADDR  host address the ports are published on (0.0.0.0)
#   HERD_GRPC_PORT     host port for the learner's gRPC (50051)
#   HERD_METRICS_PORT  host port for the learner's Prometheus /metrics (9090)
#   HERD_TOKEN         bearer token; set it and add --set server.auth_token_env=HERD_TOKEN
#                      to the learner's command to require it (the actors send it when set)
#   HERD_SET           config overrides for the learner, comma-separated KEY=VALUE
#                      (HERD_SET='seed=2,ppo.lr=3e-4'), applied before its --set arguments
#
# The learner always starts with --resume: a fresh volume starts a new run, and a restarted
# container continues the run from its newest checkpoint (same run id and step counters).

x-herd-image: &herd-image
  image: ${HERD_IMAGE:-herd:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    target: runtime

services:
  learner:
    <<: *herd-image
    command:
      - herd-learner
      - --config
      - /etc/herd/${HERD_CONFIG:-cartpole-impala.toml}
      - --listen
      - 0.0.0.0:50051
      - --run-dir
      - /data/run
      - --resume
      - --set
      - server.metrics_listen=0.0.0.0:9090
    environment:
      RUST_LOG: ${RUST_LOG:-info}
      HERD_TOKEN: ${HERD_TOKEN:-}
      HERD_SET: ${HERD_SET:-}
    volumes:
      - ${HERD_CONFIG_DIR:-../configs}:/etc/herd:ro
      # checkpoints/, tensorboard/, metrics.csv, summary.json of the run
      - herd-runs:/data
    ports:
      - ${HERD_PUBLISH_ADDR:-0.0.0.0}:${HERD_GRPC_PORT:-50051}:50051
      - ${HERD_PUBLISH_ADDR:-0.0.0.0}:${HERD_METRICS_PORT:-9090}:9090
    # A crash (or kill -9) restarts it from its last checkpoint; a finished run (exit 0) stays down.
    restart: on-failure
    read_only: true
    # SIGTERM writes a final checkpoint; open actor streams get 5 s to hang up.
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "/usr/local/bin/herd", "health", "--addr", "http://127.0.0.1:50051", "--timeout-seconds", "3"]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 30s

  actor:
    <<: *herd-image
    command: ["herd-actor"]
    environment:
      HERD_LEARNER: http://learner:50051
      HERD_TOKEN: ${HERD_TOKEN:-}
      RUST_LOG: ${RUST_LOG:-info}
    depends_on:
      learner:
        condition: service_healthy
    # Actors exit 0 when the run is finished; anything else (a crash, an OOM kill) restarts them.
    # While the learner is away they retry on their own (exponential backoff with jitter).
    restart: on-failure
    read_only: true
    stop_grace_period: 10s
    healthcheck:
      disable: true

volumes:
  herd-runs:
