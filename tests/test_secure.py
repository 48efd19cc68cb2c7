"""A secure run: only the run's own processes may speak on its keys, each only as its role.

The router is `hdqn router --secure DIR` from the files `hdqn secure init` wrote; clients are
real Zenoh sessions holding each role's credentials from those files. A denied message raises
nothing in its sender (the router drops it), so each check sends the forgeries first and then,
from each forger's session, a control that is allowed: a query answered by the receiving
session. The router takes a session's messages in the order sent and passes them on to
another session in that order, so once the control has arrived, each forgery before it has
arrived too, or was dropped: what is absent then is absent for good, with no time waited. A
forger's declared publisher must match the receiver, else Zenoh's writer-side filtering would
not even send it.

Seen here with and without access control: the first put of a publisher just after it matched
a subscriber is sometimes lost (a few in a hundred). So the path is proven with genuine puts,
repeated until one arrives, before the forgeries, and each forgery is sent three times.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import stat
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from hdqn.common.cli import main as hdqn_main
from hdqn.common.commands.secure import secure_files
from hdqn.common.config import Config, ConfigError
from hdqn.common.transport.access import SECURE_ENV, USERS, config_path, run_of
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.session import (
    ZenohSettings,
    add_zenoh_arguments,
    collect_status,
    open_session,
    session_config,
    wait_for_subscribers,
    zenoh_settings,
)
from tests.conftest import Processes, hdqn_command, reported_port, wait_until
from tests.test_faults import launcher_commands

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("secure")

RUN = "guarded"
KEYS = Keys(RUN)
ANY_PORT = "tcp/127.0.0.1:0"


def secure_init(directory: Path, *options: str) -> int:
    return hdqn_main(["secure", "init", str(directory), "--run", RUN, *options])


def passwords(directory: Path) -> dict[str, str]:
    return dict(line.split(":", 1) for line in (directory / "users.txt").read_text().split())


def test_secure_init_writes_private_credentials_and_keeps_existing_ones(tmp_path, capsys):
    directory = tmp_path / "secure"
    assert secure_init(directory) == 0
    assert f"wrote the secure run {RUN!r}" in capsys.readouterr().out
    assert sorted(p.name for p in directory.iterdir()) == sorted(
        p.name for p in secure_files(directory))
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700
    first = passwords(directory)
    assert set(first) == set(USERS) and len(set(first.values())) == len(USERS)
    assert all(len(password) >= 32 for password in first.values())
    for name in ("users.txt", *(f"{user}.json5" for user in USERS)):
        assert stat.S_IMODE((directory / name).stat().st_mode) == 0o600, name
    router = (directory / "router.json5").read_text()
    assert not any(password in router for password in first.values())
    assert run_of(directory) == RUN
    for user in USERS:
        auth = json.loads(config_path(directory, user).read_text())["transport"]["auth"]
        assert auth["usrpwd"] == {"user": user, "password": first[user]}

    assert secure_init(directory) == 2  # kept: running processes hold these passwords
    assert "--force" in capsys.readouterr().err
    assert passwords(directory) == first
    assert secure_init(directory, "--force") == 0
    assert set(passwords(directory).values()).isdisjoint(first.values())
    assert hdqn_main(["secure", "init", str(tmp_path / "other"), "--run", "a/b"]) == 2
    assert "--run: expected 1-64" in capsys.readouterr().err


def parse(role: str, argv: list[str]) -> argparse.Namespace:
    """`role`'s Zenoh options of run RUN unless `argv` names another."""
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, role)
    return parser.parse_args(["--run", RUN, *argv])


def test_every_command_takes_its_roles_file_and_the_command_line_still_wins(tmp_path,
                                                                            monkeypatch):
    directory = tmp_path / "secure"
    assert secure_init(directory) == 0
    for role in ("router", *USERS):
        settings = zenoh_settings(parse(role, ["--secure", str(directory)]), Config())
        assert settings.config_file == str(directory / f"{role}.json5")
    actor = session_config(zenoh_settings(parse("actor", [
        "--secure", str(directory), "--connect", "tcp/127.0.0.1:9001"]), Config()))
    assert actor.get_json("connect/endpoints") == '["tcp/127.0.0.1:9001"]'
    assert json.loads(actor.get_json("transport/auth/usrpwd/user")) == "actor"
    assert json.loads(actor.get_json("mode")) == "client"
    with pytest.raises(ConfigError, match="give one of them"):
        zenoh_settings(parse("actor", ["--secure", str(directory), "--zenoh-config",
                                       str(directory / "actor.json5")]), Config())
    with pytest.raises(ConfigError, match="client mode"):
        zenoh_settings(parse("actor", ["--secure", str(directory), "--mode", "peer"]), Config())
    with pytest.raises(ConfigError, match="hdqn secure init"):
        zenoh_settings(parse("actor", ["--secure", str(tmp_path / "missing")]), Config())
    with pytest.raises(ConfigError, match=f"guards run {RUN!r}, not 'other'"):
        zenoh_settings(parse("actor", ["--secure", str(directory), "--run", "other"]), Config())

    # In a container the directory comes from the environment; a given file wins over it.
    monkeypatch.setenv(SECURE_ENV, str(directory))
    assert zenoh_settings(parse("status", []), Config()).config_file == str(
        directory / "status.json5")
    other = tmp_path / "other.json5"
    other.write_text("{}")
    assert zenoh_settings(parse("status", ["--zenoh-config", str(other)]),
                          Config()).config_file == str(other)
    monkeypatch.delenv(SECURE_ENV)

    # `hdqn train --secure DIR` gives every process its role's file from DIR.
    commands = launcher_commands(7447, RUN, tmp_path / "run", actors=2,
                                 options=("--secure", str(directory)))
    for (role, _), argv in commands.items():
        assert argv[argv.index("--secure") + 1] == str(directory.resolve()), role
    default = launcher_commands(7447, RUN, tmp_path / "run", options=("--secure",))
    for argv in default.values():
        assert argv[argv.index("--secure") + 1] == str((tmp_path / "run" / "secure").resolve())
    # ... and refuses, before starting anything, a directory made for another run.
    assert hdqn_main(["train", "--secure", str(directory), "--run", "other", "--run-dir",
                      str(tmp_path / "other")]) == 2
    assert not (tmp_path / "other").exists()


# --- a router from the generated config, and clients holding each role's credentials ---------


class SecureRouter:
    def __init__(self, directory: Path, endpoint: str) -> None:
        self.directory, self.endpoint = directory, endpoint

    def config(self, role: str, **auth: str) -> zenoh.Config:
        """`role`'s client config from the directory, connecting to the router's port, its
        credentials changed by `auth`."""
        config = zenoh.Config.from_file(str(config_path(self.directory, role)))
        config.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        for key, value in auth.items():
            config.insert_json5(f"transport/auth/usrpwd/{key}", json.dumps(value))
        return config


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory) -> Iterator[SecureRouter]:
    root = tmp_path_factory.mktemp("secure")
    assert secure_init(root / "dir", "--connect", ANY_PORT, "--listen", ANY_PORT) == 0
    processes = Processes()
    try:
        process = processes.start(hdqn_command(
            "router", "--secure", str(root / "dir"), "--port-file", str(root / "router.port")),
            log_path=root / "router.log")
        port = reported_port(root / "router.port", process)
        router = SecureRouter(root / "dir", f"tcp/127.0.0.1:{port}")

        def opens() -> bool:
            try:
                zenoh.open(router.config("status")).close()
                return True
            except zenoh.ZError:
                return False

        wait_until(opens, 30, "the secure router admitting the status role", every_s=0.2)
        yield router
    finally:
        processes.end_all()


@pytest.fixture
def sessions(secure_router) -> Iterator[dict[str, zenoh.Session]]:
    """Two sessions per user: USER and USER2 (a session answers its own queries and gets its
    own puts without the router, so what is checked never comes from the same session)."""
    with contextlib.ExitStack() as stack:
        yield {f"{user}{suffix}": stack.enter_context(zenoh.open(secure_router.config(user)))
               for user in USERS for suffix in ("", "2")}


def test_a_client_without_the_runs_credentials_cannot_connect(secure_router):
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([secure_router.endpoint]))
    actor_password = passwords(secure_router.directory)["actor"]
    refused = {
        "no credentials": plain,
        "a wrong password": secure_router.config("actor", password="not-the-password"),
        "an unknown user": secure_router.config("actor", user="mallory",
                                                password=actor_password),
        "another role's password": secure_router.config(
            "actor", password=passwords(secure_router.directory)["learner"]),
    }
    for what, config in refused.items():
        started = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(config).close()
        took = time.monotonic() - started
        assert took < 20, f"{what}: refused only after {took:.0f} s, not at connect"
    zenoh.open(secure_router.config("actor")).close()  # the right ones do connect


class Received:
    """Payloads a subscriber got, in order. It keeps them in its channel (FIFO), filled in
    the order they arrive, so that a control that arrived later (`control`) is behind them."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.payloads: list[bytes] = []
        self.subscriber = session.declare_subscriber(key)

    def taken(self) -> list[bytes]:
        """Every payload arrived so far."""
        while (sample := self.subscriber.try_recv()) is not None:
            self.payloads.append(sample.payload.to_bytes())
        return self.payloads

    def until(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Put `payload` every 0.2 s until it has arrived."""
        def arrived() -> bool:
            if payload in self.taken():
                return True
            publisher.put(payload)
            return False

        wait_until(arrived, 10, f"{payload!r} delivered", every_s=0.2)


def control(sessions: dict[str, zenoh.Session], sender: str, receiver: str) -> None:
    """Returns once a query from `sender`'s session has reached `receiver`'s (a process role's
    second session) through the router: whatever `sender` sent before it has then reached
    `receiver`'s channels, or was dropped. Every user may query status/**, and a process may
    answer on status/<its role>/*."""
    key = KEYS.status(receiver.rstrip("2"), f"control-{sender}")
    queryable = sessions[receiver].declare_queryable(key)  # a FIFO channel too
    try:
        def arrived() -> zenoh.Query | None:
            sessions[sender].get(key, timeout=2)  # until the queryable is known to the router
            return queryable.try_recv()

        with wait_until(arrived, 10, f"a control query from {sender} at {receiver}",
                        every_s=0.1):
            pass
    finally:
        queryable.undeclare()


# key -> (who genuinely puts there, who receives it there and on what, who must not put there)
PUTS = {
    "params": ("learner", ("actor2", "params"), ("actor", "replay", "status")),
    "d1/actor-0": ("actor", ("replay2", "d1/*"), ("learner", "replay", "status")),
    "d2/actor-0": ("actor", ("replay2", "d2/*"), ("learner", "replay", "status")),
    "stats/actor/actor-0": ("actor", ("learner2", "stats/actor/*"),
                            ("learner", "replay", "status")),
    "priorities/0": ("learner", ("replay2", "priorities/*"), ("actor", "replay", "status")),
}


@pytest.mark.parametrize("key", PUTS)
def test_only_its_role_puts_on_a_key(sessions, key):
    genuine, (receiver, pattern), forgers = PUTS[key]
    received = Received(sessions[receiver], f"{KEYS.prefix}/{pattern}")
    genuine_publisher = sessions[genuine].declare_publisher(f"{KEYS.prefix}/{key}")
    received.until(genuine_publisher, b"genuine before")
    for forger in forgers:
        publisher = sessions[forger].declare_publisher(f"{KEYS.prefix}/{key}")
        assert wait_for_subscribers(publisher, 10), forger  # so the puts below are really sent
        for _ in range(3):
            publisher.put(f"forged by {forger}'s publisher".encode())
            sessions[forger].put(f"{KEYS.prefix}/{key}", f"forged by {forger}".encode())
            sessions[forger].delete(f"{KEYS.prefix}/{key}")
        control(sessions, forger, receiver)
    assert received.taken() == [b"genuine before"]


# key -> (who genuinely answers there, who asks, who must not answer)
ANSWERS = {
    "params/latest": ("learner", "actor2", ("actor", "replay", "status")),
    "sample": ("replay", "learner2", ("actor", "learner", "status")),
    "status/learner/0": ("learner", "status2", ("actor", "replay", "status")),
    "status/replay/0": ("replay", "actor2", ("actor", "learner", "status")),
}


@pytest.mark.parametrize("key", ANSWERS)
def test_only_its_role_answers_a_query(sessions, key):
    genuine, asker, forgers = ANSWERS[key]
    full_key = f"{KEYS.prefix}/{key}"
    queryables = [sessions[genuine].declare_queryable(
        full_key, lambda query: query.reply(full_key, b"genuine"))]
    for forger in forgers:
        queryables.append(sessions[forger].declare_queryable(
            full_key, lambda query, who=forger: query.reply(full_key, f"forged by {who}")))
        control(sessions, forger, "replay2")  # the router has taken (or denied) the declaration

    def answers() -> list[bytes]:
        replies = sessions[asker].get(full_key, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE, timeout=5)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    # Asked until the genuine queryable's declaration is in too; a query waits for every
    # queryable the router knows of, so the first answer holds all there are.
    assert wait_until(answers, 10, f"the genuine answer on {key}", every_s=0.1) == [b"genuine"]


def test_each_role_announces_only_itself_and_the_status_role_only_reads(sessions):
    tokens = {(holder, key): sessions[holder].liveliness().declare_token(f"{KEYS.prefix}/{key}")
              for holder, key in (("actor", "alive/actor/a1"), ("learner", "alive/learner/0"),
                                  ("replay", "alive/replay/0"), ("actor", "alive/learner/x"),
                                  ("actor", "alive/replay/x"), ("replay", "alive/actor/x"),
                                  ("status", "alive/status/x"), ("status", "alive/learner/y"))}
    genuine = {f"{KEYS.prefix}/alive/{name}" for name in ("actor/a1", "learner/0", "replay/0")}

    def alive() -> set[str]:
        return {str(reply.ok.key_expr) for reply in sessions["status2"].liveliness().get(
            KEYS.alive_of(), timeout=2) if reply.ok is not None}

    wait_until(lambda: alive() >= genuine, 10, "the genuine liveliness tokens")
    for holder in {holder for holder, _ in tokens}:
        control(sessions, holder, "replay2")  # the router has taken (or denied) its tokens
    assert alive() == genuine
    for token in tokens.values():
        token.undeclare()

    # The read-only role reads the run's status as hdqn status does: a query on every process's
    # key, answered by each on its own key (a reply on the query's wildcard would be denied).
    own_key = KEYS.status("learner", "0")
    queryable = sessions["learner"].declare_queryable(
        own_key, lambda query: query.reply(own_key, b"counters"))

    def answers() -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in sessions["status"].get(
            KEYS.status_of(), timeout=5) if r.ok is not None]

    assert wait_until(answers, 10, "the learner's status answer", every_s=0.1) == [b"counters"]
    queryable.undeclare()


# --- `hdqn train --secure` -----------------------------------------------------------------


@pytest.mark.slow
def test_secure_local_run_trains_and_outsiders_cannot_join(tmp_path, processes):
    run_dir = tmp_path / "run"
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run", RUN, "--run-dir",
        str(run_dir), "--port", "0", "--duration", "300", "--secure"),
        log_path=tmp_path / "train.log")  # MiniGrid: what is checked is the access, not the game
    endpoint = f"tcp/127.0.0.1:{reported_port(run_dir / 'router.port', launcher)}"
    directory = run_dir / "secure"  # the default, made by the launcher before the router
    assert run_of(directory) == RUN
    settings = ZenohSettings(run=RUN, connect=(endpoint,), explicit_connect=True,
                             config_file=str(config_path(directory, "status")),
                             connect_timeout_s=30)
    first_version: dict[str, int] = {}

    def learning(status: dict) -> bool:
        version = int(status.get("actor/actor-0", {}).get("param_version", 0))
        if version:
            first_version.setdefault("v", version)
        learner = status.get("learner/0", {})
        return (learner.get("controller_updates", 0) > 10 and "v" in first_version
                and version >= first_version["v"] + 2
                and learner.get("param_version", 0) >= version)

    with open_session(settings) as session:
        wait_until(lambda: learning(collect_status(session, KEYS, timeout_s=1.0)), 90,
                   "learner updates and the actor following two new versions", every_s=1.0)

    def status_command(*zenoh_options: str) -> subprocess.CompletedProcess:
        return subprocess.run(hdqn_command("status", "--run", RUN, "--set",
                                           "zenoh.connect_timeout_s=1", *zenoh_options),
                              capture_output=True, text=True, timeout=60)

    outsider = status_command("--connect", endpoint)
    assert outsider.returncode == 5 and "cannot open a Zenoh session" in outsider.stderr
    insider = status_command("--secure", str(directory), "--connect", endpoint, "--json")
    assert insider.returncode == 0, insider.stderr
    assert {"actor/actor-0", "learner/0", "replay/0"} <= set(json.loads(insider.stdout)["alive"])
    assert launcher.poll() is None
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=180) == 0
    children = json.loads((run_dir / "train-result.json").read_text())["children"]
    assert {name: child["exit_code"] for name, child in children.items()} == {
        "router/0": 0, "replay/0": 0, "learner/0": 0, "actor/actor-0": 0}
