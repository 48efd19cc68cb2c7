"""A secure run: only the run's own processes may speak on its keys, each only as its role.

The router is `hdqn router --secure DIR` from the files `hdqn secure init` wrote; clients are
real Zenoh sessions holding each role's credentials from those files. A denied message raises
nothing in its sender (the router drops it), so each check sends the forgeries first, then the
genuine message, and looks at what arrived once the genuine one is in. A forger's declared
publisher must match the receiver, else Zenoh's writer-side filtering would not even send it.

Seen here with and without access control: the first put of a publisher just after it matched
a subscriber is sometimes lost (a few in a hundred). So the path is proven with genuine puts,
repeated until one arrives, before the forgeries, each forgery is sent three times, and a
genuine put after them must arrive too.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import re
import signal
import stat
import subprocess
import threading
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
from tests.conftest import Processes, free_port, hdqn_command, wait_until
from tests.test_faults import launcher_commands

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("secure")

RUN = "guarded"
KEYS = Keys(RUN)
GRACE_S = 0.5  # after the genuine message arrived, for a forgery sent before it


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
        """`role`'s client config from the directory, its credentials changed by `auth`."""
        config = zenoh.Config.from_file(str(config_path(self.directory, role)))
        for key, value in auth.items():
            config.insert_json5(f"transport/auth/usrpwd/{key}", json.dumps(value))
        return config


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory) -> Iterator[SecureRouter]:
    root = tmp_path_factory.mktemp("secure")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert secure_init(root / "dir", "--connect", endpoint, "--listen", endpoint) == 0
    processes = Processes()
    try:
        processes.start(hdqn_command("router", "--secure", str(root / "dir")),
                        log_path=root / "router.log")
        router = SecureRouter(root / "dir", endpoint)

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
        assert time.monotonic() - started < 5, what
    zenoh.open(secure_router.config("actor")).close()  # the right ones do connect


class Received:
    """Payloads a subscriber got, in order."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.payloads.append(sample.payload.to_bytes())

    def until(self, publisher: zenoh.Publisher, payload: bytes) -> None:
        """Put `payload` every 0.2 s until it has arrived."""
        def arrived() -> bool:
            with self._lock:
                if payload in self.payloads:
                    return True
            publisher.put(payload)
            return False

        wait_until(arrived, 10, f"{payload!r} delivered", every_s=0.2)

    def all(self) -> set[bytes]:
        time.sleep(GRACE_S)
        with self._lock:
            return set(self.payloads)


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
            time.sleep(0.05)
    received.until(genuine_publisher, b"genuine after")
    assert received.all() == {b"genuine before", b"genuine after"}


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
    time.sleep(GRACE_S)  # the declarations reach the router
    replies = sessions[asker].get(full_key, target=zenoh.QueryTarget.ALL,
                                  consolidation=zenoh.ConsolidationMode.NONE, timeout=5)
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"genuine"]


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
    time.sleep(GRACE_S)
    assert alive() == genuine
    for token in tokens.values():
        token.undeclare()

    # The read-only role reads the run's status as hdqn status does: a query on every process's
    # key, answered by each on its own key (a reply on the query's wildcard would be denied).
    own_key = KEYS.status("learner", "0")
    queryable = sessions["learner"].declare_queryable(
        own_key, lambda query: query.reply(own_key, b"counters"))
    time.sleep(GRACE_S)
    replies = list(sessions["status"].get(KEYS.status_of(), timeout=5))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"counters"]
    queryable.undeclare()


# --- `hdqn train --secure` -----------------------------------------------------------------


@pytest.mark.slow
def test_secure_local_run_trains_and_outsiders_cannot_join(tmp_path, processes):
    port, run_dir = free_port(), tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{port}"
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--run", RUN, "--run-dir", str(run_dir), "--port",
        str(port), "--duration", "300", "--secure"), log_path=tmp_path / "train.log")
    directory = run_dir / "secure"  # the default, made by the launcher
    wait_until(lambda: config_path(directory, "status").is_file(), 30, "the secure directory")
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
    insider = status_command("--secure", str(directory), "--connect", endpoint)
    assert insider.returncode == 0, insider.stderr
    assert {"actor/actor-0", "learner/0", "replay/0"} <= set(
        re.findall(r"^(\S+/\S+)\s+alive", insider.stdout, re.MULTILINE))
    assert launcher.poll() is None
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=180) == 0
    log = (tmp_path / "train.log").read_text()
    assert "wrote the credentials and access control" in log
    for role in ("replay", "learner", "actor"):
        child_log = (run_dir / "logs" / f"{role}-{'actor-0' if role == 'actor' else '0'}.log")
        assert "Traceback" not in child_log.read_text(), role
