# make test-compose (scripts/compose_run.py) runs docker-compose.yml with this file over it, on a
# host with no image registry and no bridge network. It swaps only what cannot be had there:
#
# - the router: eclipse/zenoh cannot be pulled, so `hdqn router` from the hdqn image;
# - the network: every container shares the host's (no bridge, so no private-range address);
#   the router listens on 127.0.0.1:${HDQN_ROUTER_PORT}, and the script sets HDQN_CONNECT to
#   that endpoint for the other services (in place of tcp/router:7447);
# - the actors' pid namespace: on the host's network a container has the host's hostname, so
#   the default ids actor-<hostname>-<pid> would collide between replicas (each one's pid the
#   same) unless the pids are the host's. Their health check then finds any actor of the host.
#
# The router keeps the base file's `ports`, which the engine discards on the host's network; an
# override cannot remove them in compose v1, whose client refuses them beside network_mode host,
# so the script runs compose's merge of the two files less those (scripts/compose_run.py,
# write_config). The base image and the torch wheel are build arguments of its `docker build`.
services:
  router:
    image: ${HDQN_IMAGE:-hdqn:latest}
    command: ["router", "--listen", "tcp/127.0.0.1:${HDQN_ROUTER_PORT:-7447}"]
    network_mode: host
    healthcheck:
      test: ["CMD", "python3", "-c",
             "import socket, sys; socket.create_connection(('127.0.0.1', int(sys.argv[1])), 2)",
             "${HDQN_ROUTER_PORT:-7447}"]
  replay:
    network_mode: host
  learner:
    network_mode: host
  actor:
    network_mode: host
    pid: host
  tensorboard:  # not started (its profile is off), but compose v1 makes a network for it else
    network_mode: host
