"""`hdqn train`: a whole run on this host, as processes.

Starts a Zenoh router, the replay server, the learner and N actors, each with the same command
line that docker compose gives it, shows one progress line, and stops them all in order on
Ctrl-C, SIGTERM or when a bound is reached: actors first (they lose at most an unsent segment),
then the learner (it checkpoints), the replay server (it snapshots) and the router.

With `--secure [DIR]` the run uses Zenoh authentication and access control by role: the router
takes DIR/router.json5, each process its role's credentials, the progress line the read-only
status role. DIR defaults to <run_dir>/secure and is made with `hdqn secure init` if missing.
"""

from __future__ import annotations

import argparse
import dataclasses
import errno
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config, ConfigError, to_dict
from hdqn.common.failures import PortInUse
from hdqn.common.runtime import atomic_write, process_logger, stop_on_signals
from hdqn.common.transport.access import SECURE_ENV, check_guards, config_path

STOP_ORDER = ("actor", "learner", "replay", "router")
GRACE_S = {"actor": 10.0, "learner": 60.0, "replay": 120.0, "router": 10.0}
ROUTER_PORT_FILE = "router.port"  # in the run directory: the port the run's router listens on
ROUTER_START_S = 30.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--actors", type=int, default=1, help="actor processes (default 1)")
    parser.add_argument("--envs", type=int, help="environments per actor (default actor.envs)")
    parser.add_argument("--run", help="run name (default run.name)")
    parser.add_argument("--run-dir", help="run directory (default runs/<run>)")
    parser.add_argument("--port", type=int, default=7447,
                        help="router port on 127.0.0.1 (default 7447); 0: any free port, "
                             f"written to <run_dir>/{ROUTER_PORT_FILE} and train-result.json")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--steps", type=int, help="stop after this many environment steps "
                        "by this command's actors (a run resumed from its checkpoint counts "
                        "afresh, as --duration does; its schedule goes on from where it was)")
    parser.add_argument("--device", help="learner device: cpu, cuda, auto")
    parser.add_argument("--status-every", type=float, default=2.0, help="progress refresh, s")
    parser.add_argument("--secure", nargs="?", const="", metavar="DIR",
                        help="authentication and access control by role, from DIR (default "
                             "<run_dir>/secure, made with hdqn secure init if missing)")


class RouterStartError(RuntimeError):
    """The run's router did not come up: nothing else is started."""


@dataclass
class Child:
    role: str
    ident: str
    process: subprocess.Popen
    log_path: Path
    reported: bool = False  # its unexpected exit has been logged

    @property
    def name(self) -> str:
        return f"{self.role}/{self.ident}"


def secure_directory(args: argparse.Namespace, config: Config) -> Path | None:
    """The secure directory of `--secure [DIR]`, None without the option."""
    if args.secure is None:
        return None
    return Path(args.secure or config.run.directory() / "secure").resolve()


def child_commands(args: argparse.Namespace, config: Config,
                   port: int | None = None) -> list[tuple[str, str, list[str]]]:
    """(role, id, argv) of every process of the run, in start order: the router listens on
    --port and writes the port it got to <run_dir>/router.port; the others connect to `port`,
    the one it got (default --port)."""
    hdqn = [sys.executable, "-m", "hdqn.common.cli", "--log-level", args.log_level]
    shared = ["--profile", args.profile, "--domain", config.run.domain, "--agent",
              config.run.agent, "--run", config.run.name]
    secure = secure_directory(args, config)
    if secure is not None:
        shared += ["--secure", str(secure)]
    if args.config:
        shared += ["--config", args.config]
    for item in args.overrides:
        shared += ["--set", item]
    port_file = config.run.directory() / ROUTER_PORT_FILE
    commands = [("router", "0", [*hdqn, "router", "--listen", f"tcp/127.0.0.1:{args.port}",
                                 "--port-file", str(port_file), *shared])]
    connect = ["--connect", f"tcp/127.0.0.1:{args.port if port is None else port}"]
    commands.append(("replay", "0", [*hdqn, "replay", *connect, *shared]))
    learner = [*hdqn, "learner", *connect, *shared]
    if args.device:
        learner += ["--device", args.device]
    commands.append(("learner", "0", learner))
    for index in range(args.actors):
        actor = [*hdqn, "actor", *connect, *shared, "--id", f"actor-{index}"]
        if args.envs:
            actor += ["--envs", str(args.envs)]
        commands.append(("actor", f"actor-{index}", actor))
    return commands


class Launcher:
    def __init__(self, args: argparse.Namespace, config: Config) -> None:
        self.args, self.config = args, config
        self.run_dir = config.run.directory()
        self.log_dir = self.run_dir / "logs"
        self.children: list[Child] = []
        self.stop = threading.Event()
        self.stop_reason = ""
        self.stop_cause = ""
        self.port: int | None = None  # the router's, once it listens
        self.log = process_logger("train", config.run.name)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def request_stop(self, reason: str, cause: str = "") -> None:
        """Stop the run; `cause` (steps, duration, signal, child, actors) goes into
        <run_dir>/train-result.json for whoever needs to know why it ended."""
        if not self.stop.is_set():
            self.stop_reason = reason
            self.stop_cause = cause or "signal"
            self.stop.set()

    def write_result(self, env_steps: int, seconds: float, code: int) -> None:
        with atomic_write(self.run_dir / "train-result.json") as handle:
            handle.write(json.dumps({"stopped_by": self.stop_cause, "reason": self.stop_reason,
                                     "env_steps": env_steps, "seconds": round(seconds, 1),
                                     "exit_code": code, "router_port": self.port,
                                     "children": {c.name: {"pid": c.process.pid,
                                                           "exit_code": c.process.returncode}
                                                  for c in self.children}},
                                    indent=1).encode())

    def start(self) -> None:
        """The router first, and once it listens the others, given the port it got.
        RouterStartError when it reports none in ROUTER_START_S."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with atomic_write(self.run_dir / "config.json") as handle:
            handle.write(json.dumps(to_dict(self.config), indent=1).encode())
        port_file = self.run_dir / ROUTER_PORT_FILE
        port_file.unlink(missing_ok=True)  # an earlier run's
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop(SECURE_ENV, None)  # secure or not as this run says, not as the shell does
        self._start_child(*child_commands(self.args, self.config)[0], env)
        self.port = self._wait_for_port(port_file)
        self.log.info("router listening on %s", self.endpoint)
        for role, ident, argv in child_commands(self.args, self.config, self.port)[1:]:
            self._start_child(role, ident, argv, env)

    def _start_child(self, role: str, ident: str, argv: list[str], env: dict[str, str]) -> None:
        log_path = self.log_dir / f"{role}-{ident}.log"
        with open(log_path, "ab") as log_file:
            process = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, env=env,
                                       start_new_session=True)
        self.children.append(Child(role, ident, process, log_path))
        self.log.info("started %s/%s pid %d, log %s", role, ident, process.pid, log_path)

    def _wait_for_port(self, port_file: Path) -> int:
        router = self.children[0].process
        deadline = time.monotonic() + ROUTER_START_S
        while not port_file.exists():
            if router.poll() is not None:
                raise RouterStartError(f"the router exited with code {router.returncode} "
                                       f"before listening; see {self.children[0].log_path}")
            if self.stop.is_set():
                raise RouterStartError(f"stopped ({self.stop_reason}) before the router "
                                       "listened")
            if time.monotonic() >= deadline:
                raise RouterStartError(f"the router did not report a port in "
                                       f"{ROUTER_START_S:.0f} s ({port_file}); see "
                                       f"{self.children[0].log_path}")
            time.sleep(0.05)
        return int(port_file.read_text())

    def check_children(self) -> None:
        for child in self.children:
            code = child.process.poll()
            if code is None or child.reported:
                continue
            child.reported = True
            tail = child.log_path.read_text(errors="replace").splitlines()[-5:]
            self.log.warning("%s exited with code %s; last lines of %s:\n  %s", child.name,
                             code, child.log_path, "\n  ".join(tail))
            if child.role != "actor":
                self.request_stop(f"{child.name} exited with code {code}", "child")
        if all(c.process.poll() is not None for c in self.children if c.role == "actor"):
            self.request_stop("every actor has exited", "actors")

    def shutdown(self) -> int:
        """SIGTERM by role in STOP_ORDER, each role given its grace period; 0 if all exit 0."""
        failures = 0
        for role in STOP_ORDER:
            group = [c for c in self.children if c.role == role and c.process.poll() is None]
            for child in group:
                child.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + GRACE_S[role]
            for child in group:
                try:
                    child.process.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.log.error("%s did not stop in %.0f s; killing pid %d", child.name,
                                   GRACE_S[role], child.process.pid)
                    child.process.kill()
                    child.process.wait(timeout=10)
        for child in self.children:
            code = child.process.returncode
            # An actor that died earlier was already reported; the run itself can still be fine.
            if code not in (0, None) and child.role != "actor":
                failures += 1
            self.log.info("%s exited with code %s", child.name, code)
        return 1 if failures else 0


def refuse_a_taken_port(port: int) -> None:
    """PortInUse, before anything starts, when something listens on 127.0.0.1:`port`."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the router binds
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as error:
            if error.errno != errno.EADDRINUSE:
                raise
            raise PortInUse(f"port {port} on 127.0.0.1 is in use (another run's router?): "
                            f"stop what holds it, or pass another --port (0: any free one)"
                            ) from None


def _progress_text(status: dict[str, dict], started: float) -> str:
    from hdqn.common.commands.status import summarise

    summary = summarise(status)
    pace = summary["d1_pace"]
    pace_text = (f"{pace:.1f}/{summary['d1_ratio']:g} samples per step, actors held "
                 f"{summary['held_s']:.0f} s | " if pace is not None else "")
    return (f"[{time.monotonic() - started:6.0f}s] env steps {summary['env_steps']:,} | "
            f"updates {summary['updates']:,} (v{summary['param_version']}) | "
            f"D1 {summary['d1_size']:,} D2 {summary['d2_size']:,} | {pace_text}"
            f"episodes {summary['episodes']:,} | mean return {summary['mean_return']:.1f} | "
            f"goal success {summary['goal_success']:.0%}")


def _prepare_secure(directory: Path, run: str, endpoint: str) -> None:
    """Make the secure directory if it is missing; refuse one made for another run."""
    from hdqn.common.commands.secure import init_directory

    if not config_path(directory, "router").exists():
        try:
            init_directory(directory, run, connect=endpoint, listen=endpoint)
        except FileExistsError as error:  # a part of a secure directory
            raise ConfigError(f"--secure: {error}") from None
        print(f"hdqn train: wrote the credentials and access control of run {run!r} into "
              f"{directory} (hdqn secure init)", file=sys.stderr)
        return
    check_guards(directory, run)


def run(args: argparse.Namespace) -> int:
    if args.run:
        args.overrides = [*args.overrides, f"run.name={args.run}"]
    if args.run_dir:
        args.overrides = [*args.overrides, f"run.run_dir={args.run_dir}"]
    config = config_from_args(args)
    if args.actors < 1:
        print("hdqn train: --actors must be at least 1", file=sys.stderr)
        return 2
    if not 0 <= args.port <= 65535:
        print("hdqn train: --port must be 0 (any free port) to 65535", file=sys.stderr)
        return 2
    from hdqn.common.transport.keys import Keys
    from hdqn.common.transport.session import (
        ZenohSettings,
        ZenohSetupError,
        collect_status,
        open_session,
    )

    secure = secure_directory(args, config)
    if secure is not None:
        _prepare_secure(secure, config.run.name, f"tcp/127.0.0.1:{args.port}")
    if args.port:
        refuse_a_taken_port(args.port)
    launcher = Launcher(args, config)
    launcher.log.info("task: %s %s, agent %s", config.run.domain,
                      getattr(config, config.run.domain).env_id, config.run.agent)
    keys = Keys(config.run.name)
    started = time.monotonic()
    interactive = sys.stderr.isatty()
    env_steps = 0
    failed = False  # the router did not come up
    # SIGINT/SIGTERM during the shutdown below must not cut it short: still ours.
    with stop_on_signals(launcher.request_stop):
        try:
            launcher.start()
            settings = ZenohSettings(run=config.run.name, connect=(launcher.endpoint,),
                                     connect_timeout_s=15.0, explicit_connect=True)
            if secure is not None:
                settings = dataclasses.replace(settings,
                                               config_file=str(config_path(secure, "status")))
            with open_session(settings) as session:
                last_line = 0.0
                while not launcher.stop.wait(args.status_every):
                    launcher.check_children()
                    status = collect_status(session, keys, timeout_s=1.0)
                    text = _progress_text(status, started)
                    if interactive:
                        print("\r" + text, end="", file=sys.stderr, flush=True)
                    elif time.monotonic() - last_line >= 10.0:
                        print(text, file=sys.stderr, flush=True)
                        last_line = time.monotonic()
                    env_steps = sum(int(s.get("env_steps", 0)) for k, s in status.items()
                                    if k.startswith("actor/"))
                    if args.steps is not None and env_steps >= args.steps:
                        launcher.request_stop(f"reached {env_steps:,} env steps", "steps")
                    if args.duration is not None and time.monotonic() - started >= args.duration:
                        launcher.request_stop(f"ran {args.duration:.0f} s", "duration")
                if interactive:
                    print(file=sys.stderr)
                final = _progress_text(collect_status(session, keys, timeout_s=1.0), started)
            launcher.log.info("stopping (%s)", launcher.stop_reason)
            launcher.log.info("%s", final)
        except RouterStartError as error:
            launcher.log.error("%s", error)
            launcher.request_stop(str(error), "router")
            failed = True
        except ZenohSetupError as error:
            launcher.log.error("cannot reach the run's router: %s", error)
            launcher.check_children()
        finally:
            code = max(launcher.shutdown(), int(failed))
            launcher.write_result(env_steps, time.monotonic() - started, code)
    print(f"run directory: {launcher.run_dir} (metrics: {launcher.run_dir / 'metrics'}, "
          f"checkpoints: {launcher.run_dir / 'checkpoints'}, logs: {launcher.log_dir}); "
          f"watch with: tensorboard --logdir {launcher.run_dir / 'metrics'}")
    return code
