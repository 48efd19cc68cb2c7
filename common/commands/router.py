"""`hdqn router`: a Zenoh router for single-host runs (zenohd is not on PyPI).

A Zenoh session opened in router mode routes for every client that connects to it; the routing
runs in Zenoh's own threads, so this process only waits for SIGINT or SIGTERM and then closes
the session, which it does on every exit path.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import ConfigError
from hdqn.common.runtime import process_logger, stop_on_signals
from hdqn.common.transport.session import (
    ZenohSetupError,
    add_zenoh_arguments,
    open_session,
    session_config,
    zenoh_settings,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, "router")


def run(args: argparse.Namespace) -> int:
    if args.mode:
        raise ConfigError("hdqn router: --mode does not apply, a router is always a router")
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    # A router listens (default tcp/127.0.0.1:7447) and connects only to routers it is told of.
    settings = dataclasses.replace(
        settings, connect=settings.connect if settings.explicit_connect else ())
    log = process_logger("router", "0")
    with stop_on_signals() as stop:
        try:
            listen = json.loads(session_config(settings, "router").get_json("listen/endpoints"))
            with open_session(settings, mode="router") as session:
                log.info("zenoh router %s listening on %s", session.zid(), ", ".join(listen))
                while not stop.is_set():
                    stop.wait(1.0)
                log.info("stopping")
        except ZenohSetupError as error:
            log.error("%s", error)
            return 1
    return 0
