"""`hdqn router`: a Zenoh router for single-host runs (zenohd is not on PyPI).

A Zenoh session opened in router mode routes for every client that connects to it; the routing
runs in Zenoh's own threads, so this process only waits for SIGINT or SIGTERM and then closes
the session, which it does on every exit path.

`--port-file PATH` is for whoever starts the router and needs its port: it listens on the port
it is given, 0 for any free one (no port picked beforehand that another process could take
first), and writes the port it got into PATH once it listens. The port is read from the
router's own admin space (`@/<zid>/router`), which the option turns on read-only; a secure
router's access control still denies it to every client.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import ConfigError
from hdqn.common.runtime import atomic_write, process_logger, stop_on_signals
from hdqn.common.transport.session import (
    ZenohSetupError,
    add_zenoh_arguments,
    listening_locators,
    open_session,
    session_config,
    zenoh_settings,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, "router")
    parser.add_argument("--port-file", metavar="PATH",
                        help="once listening, write the port listened on to PATH (one line); "
                             "with it --listen tcp/127.0.0.1:0 takes any free port. Needs one "
                             "listen endpoint")


def write_port_file(path: Path, locators: list[str]) -> int:
    """Write the port of the one locator to `path`, atomically; return it."""
    [locator] = locators
    port = int(locator.rsplit(":", 1)[1].split("#")[0])
    with atomic_write(path) as handle:
        handle.write(f"{port}\n".encode())
    return port


def run(args: argparse.Namespace) -> int:
    if args.mode:
        raise ConfigError("--mode does not apply, a router is always a router")
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    # A router listens (default tcp/127.0.0.1:7447) and connects only to routers it is told of.
    settings = dataclasses.replace(
        settings, connect=settings.connect if settings.explicit_connect else (),
        admin_space=bool(args.port_file))
    log = process_logger("router", "0")
    with stop_on_signals() as stop:
        try:
            listen = json.loads(session_config(settings, "router").get_json("listen/endpoints"))
            if args.port_file and len(listen) != 1:
                raise ConfigError(f"--port-file needs one listen endpoint, not {len(listen)} "
                                  f"({', '.join(listen) or 'none'})")
            with open_session(settings, mode="router") as session:
                if args.port_file:
                    listen = listening_locators(session)
                    write_port_file(Path(args.port_file), listen)
                log.info("zenoh router %s listening on %s", session.zid(), ", ".join(listen))
                while not stop.is_set():
                    stop.wait(1.0)
                log.info("stopping")
        except ZenohSetupError as error:
            log.error("%s", error)
            return 1
    return 0
