# A run of h-DQN in containers: the Zenoh router, the replay server, the learner and N actors.
#
#   docker compose up -d --scale actor=8                 # 8 actors
#   docker compose --profile tensorboard up -d           # and TensorBoard on port 6006
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up -d   # learner on a GPU
#   docker compose logs -f replay learner                # actors joining and leaving
#   docker compose exec learner hdqn status --connect tcp/router:7447 --run default
#
# Settings come from the environment or a .env file beside this one: HDQN_RUN (run name,
# default "default"), HDQN_PROFILE ("paper" by default; "test" for a small machine),
# HDQN_DOMAIN ("montezuma" by default, or "minigrid"), HDQN_AGENT ("hdqn", or "dqn": flat DQN),
# HDQN_LOG_LEVEL (INFO), HDQN_ROUTER_PORT (the router's port on the host, 7447, where actors
# on other hosts attach), HDQN_TENSORBOARD_PORT (6006), HDQN_IMAGE (hdqn:latest) and
# HDQN_CONNECT (the endpoint every hdqn service connects to and checks its health through,
# tcp/router:7447; another only where the router is not this file's router service, as in
# tests/compose/docker-compose.test.yml, whose services share the host's network).
#
# Every hdqn service runs the command line that `hdqn train` gives the same process
# (common/commands/train.py, child_commands) with tcp/router:7447 as the endpoint, and an actor's id
# defaults to actor-<container hostname>-<pid>, unique per replica. The dependencies give the
# stop order of `hdqn train`: actors, then the learner (it checkpoints), then the replay server
# (it snapshots), then the router; the grace periods are the launcher's.

x-hdqn: &hdqn
  image: ${HDQN_IMAGE:-hdqn:latest}
  build: .
  init: true
  restart: unless-stopped
  environment:
    PYTHONUNBUFFERED: "1"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/[::]:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    ports:
      - "${HDQN_ROUTER_PORT:-7447}:7447"
    restart: unless-stopped
    healthcheck:
      test: ["CMD-SHELL", "nc -z 127.0.0.1 7447"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 5s

  replay:
    <<: *hdqn
    command: ["--log-level", "${HDQN_LOG_LEVEL:-INFO}", "replay",
              "--connect", "${HDQN_CONNECT:-tcp/router:7447}",
              "--profile", "${HDQN_PROFILE:-paper}", "--domain", "${HDQN_DOMAIN:-montezuma}",
              "--agent", "${HDQN_AGENT:-hdqn}", "--run", "${HDQN_RUN:-default}",
              "--set", "run.run_dir=/runs/${HDQN_RUN:-default}"]
    volumes:
      - runs:/runs
      - replay-snapshots:/runs/${HDQN_RUN:-default}/replay
    depends_on:
      router:
        condition: service_healthy
    stop_grace_period: 120s
    healthcheck:
      test: ["CMD", "hdqn", "health", "replay",
             "--connect", "${HDQN_CONNECT:-tcp/router:7447}", "--run", "${HDQN_RUN:-default}"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 600s  # restoring a full D1 snapshot (about 7 GB) takes a while

  learner:
    <<: *hdqn
    command: ["--log-level", "${HDQN_LOG_LEVEL:-INFO}", "learner",
              "--connect", "${HDQN_CONNECT:-tcp/router:7447}",
              "--profile", "${HDQN_PROFILE:-paper}", "--domain", "${HDQN_DOMAIN:-montezuma}",
              "--agent", "${HDQN_AGENT:-hdqn}", "--run", "${HDQN_RUN:-default}",
              "--set", "run.run_dir=/runs/${HDQN_RUN:-default}"]
    volumes:
      - runs:/runs
      - checkpoints:/runs/${HDQN_RUN:-default}/checkpoints
    depends_on:
      router:
        condition: service_healthy
      replay:
        condition: service_started
    stop_grace_period: 60s
    healthcheck:
      test: ["CMD", "hdqn", "health", "learner",
             "--connect", "${HDQN_CONNECT:-tcp/router:7447}", "--run", "${HDQN_RUN:-default}"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 120s

  actor:
    <<: *hdqn
    command: ["--log-level", "${HDQN_LOG_LEVEL:-INFO}", "actor",
              "--connect", "${HDQN_CONNECT:-tcp/router:7447}",
              "--profile", "${HDQN_PROFILE:-paper}", "--domain", "${HDQN_DOMAIN:-montezuma}",
              "--agent", "${HDQN_AGENT:-hdqn}", "--run", "${HDQN_RUN:-default}",
              "--set", "run.run_dir=/runs/${HDQN_RUN:-default}"]
    depends_on:
      router:
        condition: service_healthy
      learner:
        condition: service_started
    stop_grace_period: 10s
    healthcheck:
      # Without --id: an actor of this container (its id starts with actor-<hostname>-).
      test: ["CMD", "hdqn", "health", "actor",
             "--connect", "${HDQN_CONNECT:-tcp/router:7447}", "--run", "${HDQN_RUN:-default}"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  tensorboard:
    <<: *hdqn
    profiles: ["tensorboard"]
    entrypoint: ["tensorboard"]
    command: ["--logdir", "/runs", "--host", "0.0.0.0", "--port", "6006"]
    ports:
      - "${HDQN_TENSORBOARD_PORT:-6006}:6006"
    volumes:
      - runs:/runs:ro
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:6006', timeout=5)"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 30s

volumes:
  runs:              # /runs/<run>/metrics: the learner's TensorBoard events and CSV
  checkpoints:       # the learner's checkpoints (it resumes from the newest)
  replay-snapshots:  # D1 and D2, written every replay.snapshot_interval_s and on stop
