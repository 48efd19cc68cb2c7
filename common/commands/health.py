"""`hdqn health ROLE`: exit 0 only while that process of the run is alive (a container check).

Presence is the process's liveliness token, hdqn/<run>/alive/<role>/<id>, as every other
process sees it through the router. Without `--id`, an actor means "an actor of this host":
an actor's default id is actor-<hostname>-<pid> (`keys.default_actor_id`), and in a container the
hostname is the container's own, so a health check run beside the actor finds it by that prefix
although its own pid differs.
"""

from __future__ import annotations

import argparse

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.failures import ProcessMissing
from hdqn.common.transport.keys import Keys, host_actor_prefix
from hdqn.common.transport.session import (
    add_zenoh_arguments,
    alive_members,
    open_session,
    zenoh_settings,
)

ROLES = ("replay", "learner", "actor")
DEFAULT_IDS = {"replay": "0", "learner": "0"}  # the ids `hdqn replay` and `hdqn learner` take


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, "status")  # read-only
    parser.add_argument("role", choices=ROLES, help="the role of the process to look for")
    parser.add_argument("--id", help="its id (default 0; an actor: any actor of this host)")
    parser.add_argument("--timeout", type=float, default=3.0,
                        help="seconds to wait for the router's answer (default 3)")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    keys = Keys(config.run.name)
    with open_session(settings) as session:
        ids = [ident for _, ident in alive_members(session, keys, args.role, args.timeout)]
    if args.id or args.role != "actor":
        wanted = args.id or DEFAULT_IDS[args.role]
        matches = [ident for ident in ids if ident == wanted]
        what = f"{args.role}/{wanted}"
    else:
        prefix = host_actor_prefix()
        matches = [ident for ident in ids if ident.startswith(prefix)]
        what = f"an actor of this host ({prefix}*)"
    if not matches:
        raise ProcessMissing(f"{what} is not alive in run {config.run.name}: start it (`hdqn "
                             f"{args.role} --run {config.run.name}`), or check --run, --id "
                             f"and --connect")
    print(f"alive in run {config.run.name}: {', '.join(f'{args.role}/{m}' for m in matches)}")
    return 0
