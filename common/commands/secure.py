"""`hdqn secure init DIR`: what a secure run needs, made with Zenoh's own means.

It writes a random password per user (from `secrets`), the router's dictionary of them, the
router's config (authentication on, access control by role, default deny: see
common/transport/access.py) and one client config per user, which every hdqn command takes as
`--zenoh-config DIR/<role>.json5` or `--secure DIR`. Files that hold a password are readable by
their owner only. Existing files are kept unless `--force`: new passwords lock out every
process still holding the old ones.
"""

from __future__ import annotations

import argparse
import json
import re
import secrets
from pathlib import Path

from hdqn.common.config import Config, ConfigError
from hdqn.common.failures import BadInput
from hdqn.common.runtime import atomic_write
from hdqn.common.transport.access import (
    DEFAULT_ENDPOINT,
    ROUTER,
    USERS,
    USERS_FILE,
    client_config,
    config_path,
    dictionary,
    router_config,
)
from hdqn.common.transport.keys import check_key_chunk

README = "README.txt"
_ENDPOINT = re.compile(r"[a-z0-9]+/\S+\Z")

_README_TEXT = """\
The Zenoh credentials and router configuration of the secure hdqn run {run!r}, written by
`hdqn secure init`. Keep this directory private: {users} and the roles' *.json5 hold
passwords (they are mode 600).

  {users:<13} user:password lines, the router's dictionary (transport.auth.usrpwd)
  router.json5  the router: authentication on, access control by role on hdqn/{run}/**,
                default deny (it names {users} by its absolute path)
  replay.json5  the replay server's client config, user "replay"
  learner.json5 the learner's, user "learner"
  actor.json5   every actor's, user "actor"
  status.json5  read-only tools: hdqn status, hdqn health, the progress of hdqn train

Who may send what (everything else is dropped by the router):
  learner  puts params and priorities/*, answers params/latest, asks sample, reads stats/actor/*
  actor    puts d1/*, d2/* and stats/actor/*, reads params, asks params/latest
  replay   reads d1/*, d2/*, priorities/*, answers sample
  status   reads stats/**
  each process role holds its liveliness token alive/<role>/* and answers status/<role>/*;
  every user may follow alive/** and ask status/**.

Use:
  hdqn train --secure {directory} --run {run}
      the whole run on this host
  hdqn router --secure {directory} --listen tcp/0.0.0.0:7447
      a router that other hosts reach
  hdqn actor --secure {directory} --run {run} --connect tcp/HOST:7447
  hdqn status --secure {directory} --run {run}
A command's --connect and --listen win over the endpoints in these files. To attach an actor
from another host, copy actor.json5 there (mode 600) and pass it with --zenoh-config.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = actions.add_parser(
        "init", help="write a secure run's credentials and Zenoh configs into DIR",
        description="Write per-role passwords, the router's config with authentication and "
                    "access control, and one client config per role into DIR.")
    init.add_argument("directory", metavar="DIR", help="where the files go (created, mode 700)")
    init.add_argument("--run", default=Config().run.name,
                      help="the run whose keys the router guards (default run.name, default)")
    init.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                      help=f"the router endpoint the clients connect to (default "
                           f"{DEFAULT_ENDPOINT}; a command's --connect wins)")
    init.add_argument("--listen", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                      help=f"where the router listens (default {DEFAULT_ENDPOINT}; "
                           "hdqn router --listen wins)")
    init.add_argument("--force", action="store_true",
                      help="write new credentials over existing files")


def secure_files(directory: str | Path) -> list[Path]:
    """Every file `init_directory` writes there."""
    directory = Path(directory)
    return [directory / USERS_FILE, config_path(directory, ROUTER),
            *(config_path(directory, user) for user in USERS), directory / README]


def _json(value: object) -> bytes:
    return (json.dumps(value, indent=2) + "\n").encode()


def init_directory(directory: str | Path, run: str, connect: str = DEFAULT_ENDPOINT,
                   listen: str = DEFAULT_ENDPOINT, force: bool = False) -> list[Path]:
    """Write the files of a secure run of `run` into `directory`; FileExistsError names the
    files already there unless `force`."""
    check_key_chunk(run, "--run")
    for what, endpoint in (("--connect", connect), ("--listen", listen)):
        if not _ENDPOINT.match(endpoint):
            raise ConfigError(f"{what}: expected an endpoint like {DEFAULT_ENDPOINT}, "
                              f"got {endpoint!r}")
    directory = Path(directory).resolve()
    existing = [path for path in secure_files(directory) if path.exists()]
    if existing and not force:
        raise FileExistsError(f"{directory} already holds {', '.join(p.name for p in existing)}; "
                              "--force writes new credentials over them (every process of the "
                              "run then needs the new files)")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    passwords = {user: secrets.token_urlsafe(24) for user in USERS}
    users_file = directory / USERS_FILE
    with atomic_write(users_file, private=True) as handle:
        handle.write(dictionary(passwords).encode())
    with atomic_write(config_path(directory, ROUTER)) as handle:
        handle.write(_json(router_config(run, listen, users_file)))
    for user, password in passwords.items():
        with atomic_write(config_path(directory, user), private=True) as handle:
            handle.write(_json(client_config(user, password, connect)))
    with atomic_write(directory / README) as handle:
        handle.write(_README_TEXT.format(run=run, users=USERS_FILE,
                                         directory=directory).encode())
    return secure_files(directory)


def run(args: argparse.Namespace) -> int:
    try:
        written = init_directory(args.directory, args.run, args.connect, args.listen,
                                 args.force)
    except FileExistsError as error:  # its message says: --force, or another DIR
        raise BadInput(str(error)) from None
    print(f"wrote the secure run {args.run!r} into {written[0].parent}: "
          f"{', '.join(p.name for p in written)}")
    return 0
