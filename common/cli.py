"""The `hdqn` command: one entry point, one subcommand per role or tool.

Subcommands are imported only when chosen, so `hdqn mdp` never loads torch or Zenoh. Each
subcommand module exposes `add_arguments(parser)` and `run(args) -> int`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Mapping

from hdqn.common import agents
from hdqn.common.config import Config, ConfigError, load_config, run_choices

DOMAIN_NAMES, AGENT_NAMES = run_choices("domain"), agents.names()

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "mdp": ("hdqn.common.mdp.experiment",
            "the paper's six-state experiment, h-DQN vs Q-learning"),
    "entities": ("hdqn.common.commands.entities",
                 "draw and list the detected entities of Montezuma's room 1"),
    "router": ("hdqn.common.commands.router", "a Zenoh router for single-host runs"),
    "replay": ("hdqn.replay_server.server", "the replay server holding D1 and D2"),
    "learner": ("hdqn.learner.process", "the learner: updates the networks, broadcasts them"),
    "actor": ("hdqn.actors.actor", "an actor: plays the run's game, publishes D1 and D2"),
    "train": ("hdqn.common.commands.train",
              "a whole run on this host: router, replay, learner, actors"),
    "secure": ("hdqn.common.commands.secure",
               "credentials and access control for a secure run (secure init DIR)"),
    "status": ("hdqn.common.commands.status", "the processes alive in a run and their counters"),
    "health": ("hdqn.common.commands.health",
               "exit 0 while a process of a run is alive (containers)"),
    "eval": ("hdqn.actors.evaluate", "play a checkpoint: scores table, optional gameplay video"),
    "plot": ("hdqn.learner.plots", "the paper's Figure 6 and learner plots from a run's metrics"),
}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every config-driven subcommand takes."""
    parser.add_argument("--config", metavar="FILE", help="a TOML file of overrides")
    parser.add_argument("--profile", default="paper", help="named defaults: paper (default), test")
    parser.add_argument("--domain", choices=DOMAIN_NAMES,
                        help="the game: montezuma (the paper's; default run.domain) or minigrid")
    parser.add_argument("--agent", choices=AGENT_NAMES,
                        help="hdqn (default run.agent) or dqn, the flat baseline")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.NAME=VALUE", help="override one value (repeatable)")


def config_from_args(args: argparse.Namespace, flags: Mapping[str, str] | None = None,
                     ) -> Config:
    """The config of a subcommand's options: --domain and --agent come before every --set;
    `flags` (option name -> config key, e.g. envs -> actor.envs) name a command's own options
    that set a config value, and those given win over --set."""
    chosen = [f"run.{name}={getattr(args, name)}" for name in ("domain", "agent")
              if getattr(args, name, None)]
    given = [f"{key}={getattr(args, name)}" for name, key in (flags or {}).items()
             if getattr(args, name, None) is not None]
    return load_config(args.config, [*chosen, *args.overrides, *given], args.profile)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="hdqn", description="h-DQN: hierarchical deep RL")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if a in SUBCOMMANDS), None)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub = commands.add_parser(name, help=help_text, description=help_text)
        sub.set_defaults(module=module_name)
        if name == chosen:
            importlib.import_module(module_name).add_arguments(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    try:
        return int(importlib.import_module(args.module).run(args) or 0)
    except ConfigError as error:
        print(f"hdqn {args.command}: config error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
