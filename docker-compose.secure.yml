# The run of docker-compose.yml with Zenoh authentication and access control by role
# (docs/secure.md): the router admits only the run's users, and each may send only what its
# role sends.
#
#   hdqn secure init ./secure --run default              # once, on the host (any run name)
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d --scale actor=4
#
# The directory `hdqn secure init` wrote (HDQN_SECURE_DIR, default ./secure beside this file) is
# mounted read-only at /secure in every service. The router (zenohd) takes /secure/router.json5,
# its dictionary named where the mount puts it; every hdqn command, health checks included,
# finds its role's credentials there through HDQN_SECURE (replay.json5, learner.json5,
# actor.json5; status.json5 for hdqn health). HDQN_RUN must be the run the directory was made
# for: the router's rules cover hdqn/<that run>/** only. The files of the roles are mode 600:
# the services read them as root.

x-secure-dir: &secure-dir "${HDQN_SECURE_DIR:-./secure}:/secure:ro"

x-secure-hdqn: &secure-hdqn
  environment:
    HDQN_SECURE: /secure
  volumes:
    - *secure-dir

services:
  router:
    command: ["-c", "/secure/router.json5",
              "--cfg", "transport/auth/usrpwd/dictionary_file:\"/secure/users.txt\"",
              "--listen", "tcp/[::]:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    volumes:
      - *secure-dir

  replay: *secure-hdqn
  learner: *secure-hdqn
  actor: *secure-hdqn
