"""The `hdqn` command: one entry point, one subcommand per role or tool.

Subcommands are imported only when chosen, so `hdqn mdp` never loads torch or Zenoh. Each
subcommand module exposes `add_arguments(parser)` and `run(args) -> int`.

A mistake of the user's ends every subcommand the same way: one line on stderr that says what
to do, and the exit code of its kind (`EXIT_CODES`, shown by `hdqn --help`). Modules raise the
kinds of `common/failures.py`; `main` alone turns them into the line and the code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import textwrap
import threading
from collections.abc import Mapping
from dataclasses import dataclass

from hdqn.common import agents
from hdqn.common.config import Config, ConfigError, load_config, run_choices
from hdqn.common.failures import (
    BAD_PATH,
    NO_SPACE,
    AlreadyRunning,
    BadInput,
    CheckpointUnusable,
    DiskFull,
    Misfit,
    PortInUse,
    ProcessMissing,
    RouterUnreachable,
    no_space,
)
from hdqn.common.runtime import return_free_memory_periodically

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

# The processes of a run, alive for hours: their free heap goes back to the system.
LONG_LIVED = frozenset({"router", "replay", "learner", "actor"})


@dataclass(frozen=True)
class ExitCode:
    """One exit code: what it means, and the failure kinds that end a command with it."""

    code: int
    meaning: str
    kinds: tuple[type[BaseException], ...] = ()


INTERRUPTED = 130
EXIT_CODES = (
    ExitCode(0, "done"),
    ExitCode(1, "anything else: a process of `hdqn train` failed (its log says why), the "
                "entities not found, or a bug (with a traceback)"),
    ExitCode(2, "a bad config, option, argument or path; a process whose config does not fit "
                "the run's (an actor of another profile, domain or agent)",
             (ConfigError, BadInput, Misfit)),
    ExitCode(3, "the run already has a learner", (AlreadyRunning,)),
    ExitCode(4, "a checkpoint that is missing, not a checkpoint, corrupted, or of another "
                "domain, agent, goal set or network shape", (CheckpointUnusable,)),
    ExitCode(5, "no Zenoh session: the router is unreachable or refuses this process",
             (RouterUnreachable,)),
    ExitCode(6, "a process the command needs is not alive in the run (status: any; health: "
                "the one asked about; actor: a replay server to take its data)",
             (ProcessMissing,)),
    ExitCode(7, "a port to listen on is in use", (PortInUse,)),
    ExitCode(8, "no space left on the disk written to (checkpoint, snapshot, run directory, "
                "output)", (DiskFull,)),
    ExitCode(INTERRUPTED, "interrupted (Ctrl-C)"),
)


def failure_exit(error: BaseException) -> tuple[int, str] | None:
    """(exit code, the one line to print) of a failure the user caused; None for a bug.

    An OSError counts by its errno: a full disk, or a path that cannot be written as given."""
    if isinstance(error, OSError) and error.errno in NO_SPACE:
        error = no_space(error.filename)
    elif isinstance(error, OSError) and error.errno in BAD_PATH:
        error = BadInput(f"{error.filename or 'a path given'}: {error.strerror}: check the "
                         f"path and its permissions")
    for exit_code in EXIT_CODES:
        if isinstance(error, exit_code.kinds):
            text = f"config error: {error}" if isinstance(error, ConfigError) else str(error)
            return exit_code.code, text
    return None


def exit_codes_text() -> str:
    """The exit-code table of `hdqn --help`."""
    return "exit codes, the same for every command:\n" + "\n".join(
        textwrap.fill(item.meaning, 88, initial_indent=f"  {item.code:<4} ",
                      subsequent_indent=" " * 7) for item in EXIT_CODES)


_FAILURE_SAID = threading.Event()  # the main thread has printed the command's one line
# Held while a thread's failure is logged and while the main thread prints its line, so that
# the line is the last whatever the threads' timing (a check and a log call are two steps).
_FAILURE_OUTPUT = threading.Lock()


def _thread_failure_hook(command: str) -> None:
    """A thread that dies of a user's failure (a library's writer thread on a full disk) logs
    one line, not a traceback; the main thread meets the same failure and exits with it, so a
    thread that dies after that line was printed says nothing more."""
    default = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        failure = failure_exit(args.exc_value) if args.exc_value is not None else None
        if failure is None:
            default(args)
            return
        with _FAILURE_OUTPUT:
            if not _FAILURE_SAID.is_set():
                logging.getLogger("hdqn").warning("hdqn %s: thread %s stopped: %s", command,
                                                  getattr(args.thread, "name", "?"), failure[1])

    threading.excepthook = hook


class OneLineParser(argparse.ArgumentParser):
    """A bad option or argument is one line, like every other mistake, not the usage text."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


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
    parser = OneLineParser(prog="hdqn", description="h-DQN: hierarchical deep RL",
                           epilog=exit_codes_text(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log-level", default="INFO", type=str.upper,
                        choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="default INFO")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if a in SUBCOMMANDS), None)
    subparsers = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub = subparsers[name] = commands.add_parser(name, help=help_text,
                                                     description=help_text)
        sub.set_defaults(module=module_name)
        if name == chosen:
            importlib.import_module(module_name).add_arguments(sub)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # said by the subcommand, whose --help lists what it takes
        subparsers[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    logging.basicConfig(level=args.log_level,
                        format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    _thread_failure_hook(args.command)
    if args.command in LONG_LIVED:
        return_free_memory_periodically()
    try:
        return int(importlib.import_module(args.module).run(args) or 0)
    except KeyboardInterrupt:
        return INTERRUPTED
    except Exception as error:
        failure = failure_exit(error)
        if failure is None:
            raise  # not the user's mistake: the traceback says where
        code, text = failure
        with _FAILURE_OUTPUT:
            _FAILURE_SAID.set()
            print(f"hdqn {args.command}: {text}", file=sys.stderr, flush=True)
        return code


if __name__ == "__main__":
    sys.exit(main())
