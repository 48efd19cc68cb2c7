"""Who may say what on a run's keys: the Zenoh configurations of a secure run.

A secure run uses Zenoh's own means, no home-made cryptography: the router admits only the
users of its dictionary (`transport.auth.usrpwd`; a wrong password or none is refused at
connect) and its `access_control` denies every message by default. The rules gate what the
router receives from a client (ingress) by the client's user, one user per role, and let
through what it sends on (egress) within the run's keys, so a message reaches a process only
if its sender was allowed to send it. A denied message is dropped by the router without an
error to its sender.

A rule matches the key expressions it includes: `d1/*` covers `d1/actor-3` and a put on
`d1/*`, not one on `**`; no ingress rule is on the whole key space, so no one may put, answer
or subscribe there with a wildcard. The egress rule allows declarations too, because Zenoh's
writer-side filtering sends nothing from a declared publisher (querier) that sees no
subscriber (queryable) declared to it.

This module builds the files' contents and names them; `hdqn secure init` writes them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hdqn.common.config import ConfigError
from hdqn.common.transport.keys import Keys, check_key_chunk

PROCESS_ROLES = ("replay", "learner", "actor")  # hold a liveliness token and answer status
USERS = (*PROCESS_ROLES, "status")  # `status`: read-only, for hdqn status, health, train
ROUTER = "router"
CONFIG_ROLES = (ROUTER, *USERS)  # each has its <role>.json5 in a secure directory
USERS_FILE = "users.txt"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
SECURE_ENV = "HDQN_SECURE"  # a secure directory for commands given no --secure (containers)

Rule = tuple[str, tuple[str, ...], tuple[str, ...]]  # id, messages, keys under hdqn/<run>/

# What every user may send: follow presence and read status.
_EVERYONE: tuple[Rule, ...] = (
    ("watch_presence", ("declare_liveliness_subscriber", "liveliness_query"), ("alive/**",)),
    ("read_status", ("query",), ("status/**",)),
)
# What each user may send besides; anything not listed is denied.
_SENDS: dict[str, tuple[Rule, ...]] = {
    "replay": (
        ("replay_takes_experience", ("declare_subscriber",), ("d1/*", "d2/*", "priorities/*")),
        ("replay_answers_sample", ("declare_queryable", "reply"), ("sample",)),
    ),
    "learner": (
        ("learner_broadcasts", ("put",), ("params", "priorities/*")),
        ("learner_answers_latest", ("declare_queryable", "reply"), ("params/latest",)),
        ("learner_samples", ("query",), ("sample",)),
        ("learner_gathers_stats", ("declare_subscriber",), ("stats/actor/*",)),
    ),
    "actor": (
        ("actor_sends_experience", ("put",), ("d1/*", "d2/*", "stats/actor/*")),
        ("actor_follows_params", ("declare_subscriber",), ("params",)),
        ("actor_asks_latest", ("query",), ("params/latest",)),
    ),
    "status": (
        ("status_watches_stats", ("declare_subscriber",), ("stats/**",)),
    ),
}
# What the router passes on to any user, within the run's keys.
_DELIVER: Rule = ("deliver", ("put", "query", "reply", "liveliness_token", "declare_subscriber",
                              "declare_queryable"), ("**",))


def config_path(directory: str | Path, role: str) -> Path:
    """The Zenoh config of `role` ('router' or one of USERS) in a secure directory."""
    if role not in CONFIG_ROLES:
        raise ConfigError(f"no secure config for role {role!r}: expected one of "
                          f"{', '.join(CONFIG_ROLES)}")
    return Path(directory) / f"{role}.json5"


def _sends(user: str) -> tuple[Rule, ...]:
    """What `user` may send: its role's rules, and for a process its presence and status on
    its own role's keys only."""
    if user not in PROCESS_ROLES:
        return _SENDS[user]
    return (*_SENDS[user], (f"{user}_presence", ("liveliness_token",), (f"alive/{user}/*",)),
            (f"{user}_status", ("declare_queryable", "reply"), (f"status/{user}/*",)))


def _rule(prefix: str, rule: Rule, flow: str) -> dict[str, Any]:
    rule_id, messages, keys = rule
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": [f"{prefix}/{key}" for key in keys]}


def access_control(run: str) -> dict[str, Any]:
    """The router's `access_control` section for run `run`: default deny, one subject a user."""
    prefix = Keys(run).prefix
    rules = [_rule(prefix, rule, "ingress") for rule in _EVERYONE]
    rules += [_rule(prefix, rule, "ingress") for user in USERS for rule in _sends(user)]
    rules.append(_rule(prefix, _DELIVER, "egress"))
    common = [rule[0] for rule in _EVERYONE] + [_DELIVER[0]]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": user, "usernames": [user]} for user in USERS],
        "policies": [{"id": user, "subjects": [user],
                      "rules": common + [rule[0] for rule in _sends(user)]} for user in USERS],
    }


def router_config(run: str, listen: str, users_file: Path) -> dict[str, Any]:
    """A router that authenticates every client against `users_file` and applies the rules."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(users_file)}}},
        "access_control": access_control(run),
    }


def client_config(user: str, password: str, connect: str) -> dict[str, Any]:
    """A client of the router that logs in as `user`."""
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }


def dictionary(passwords: dict[str, str]) -> str:
    """The router's user:password lines (Zenoh splits each at its first ':')."""
    for user, password in passwords.items():
        if not user or not password or ":" in user or "\n" in user + password:
            raise ValueError(f"user {user!r}: a user and a password, no ':' in the user, "
                             "no line breaks")
    return "".join(f"{user}:{password}\n" for user, password in passwords.items())


def run_of(directory: str | Path) -> str:
    """The run whose keys a secure directory's router config guards; ConfigError if none."""
    path = config_path(directory, ROUTER)
    try:
        rules = json.loads(path.read_text())["access_control"]["rules"]
        runs = {key.split("/")[1] for rule in rules for key in rule["key_exprs"]
                if key.startswith("hdqn/")}
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist: make the directory with "
                          f"`hdqn secure init {directory} --run NAME`") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError) as error:
        raise ConfigError(f"{path}: not a router config of `hdqn secure init` ({error})") from None
    if len(runs) != 1:
        raise ConfigError(f"{path}: expected the rules of one run, found {sorted(runs)}")
    return check_key_chunk(runs.pop(), f"the run of {path}")


def check_guards(directory: str | Path, run: str) -> None:
    """ConfigError when the directory's router config guards another run's keys (with it,
    every message of `run` would be denied); a directory without one (an actor's copy on
    another host) is not checked."""
    if not config_path(directory, ROUTER).exists():
        return
    guarded = run_of(directory)
    if guarded != run:
        raise ConfigError(f"{directory} guards run {guarded!r}, not {run!r}: make one for this "
                          f"run with `hdqn secure init DIR --run {run}`")
