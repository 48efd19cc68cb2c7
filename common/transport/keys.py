"""Every Zenoh key expression of a run, built in one place (DESIGN.md, "Zenoh key space").

Keys are plain strings: this module needs no Zenoh. A run, role or id used inside a key is one
key chunk: 1-64 of [A-Za-z0-9_.-], so nothing in it is a separator, a wildcard, or needs
escaping in a log line.
"""

from __future__ import annotations

import os
import re
import socket

from hdqn.common.config import ConfigError

ROLES = ("router", "replay", "learner", "actor", "status")
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")
_NOT_IN_KEY = re.compile(r"[^A-Za-z0-9_.\-]")
_HOST_CHARS = 50  # "actor-" + host + "-" + a pid of up to 7 digits stays within a chunk


def check_key_chunk(value: str, what: str) -> str:
    """`value` if it can stand inside a key, else ConfigError naming `what`."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ConfigError(f"{what}: expected 1-64 of [A-Za-z0-9_.-], got {value!r}")
    return value


def host_actor_prefix(hostname: str | None = None) -> str:
    """The start of the default id of every actor started on this host: actor-<hostname>-."""
    host = _NOT_IN_KEY.sub("-", hostname or socket.gethostname())[:_HOST_CHARS] or "host"
    return f"actor-{host}-"


def default_actor_id() -> str:
    """actor-<hostname>-<pid>: unique across containers (each has its own hostname, and every
    one's pid may be 1) and across the processes of one host."""
    return f"{host_actor_prefix()}{os.getpid()}"


class Keys:
    """The key space of one run: hdqn/<run>/..."""

    def __init__(self, run: str) -> None:
        self.run = check_key_chunk(run, "run name")
        self.prefix = f"hdqn/{run}"

    def _leaf(self, *chunks: str) -> str:
        for chunk in chunks:
            check_key_chunk(chunk, "key chunk")
        return "/".join((self.prefix, *chunks))

    # data, from actors and the learner
    def d1(self, actor: str) -> str:
        return self._leaf("d1", actor)

    def d2(self, actor: str) -> str:
        return self._leaf("d2", actor)

    def priorities(self, learner: str) -> str:
        return self._leaf("priorities", learner)

    @property
    def d1_all(self) -> str:
        return f"{self.prefix}/d1/*"

    @property
    def d2_all(self) -> str:
        return f"{self.prefix}/d2/*"

    @property
    def priorities_all(self) -> str:
        return f"{self.prefix}/priorities/*"

    # parameters and sampling
    @property
    def params(self) -> str:
        return f"{self.prefix}/params"

    @property
    def params_latest(self) -> str:
        return f"{self.prefix}/params/latest"

    @property
    def sample(self) -> str:
        return f"{self.prefix}/sample"

    # observability and presence
    def status(self, role: str, ident: str) -> str:
        return self._leaf("status", role, ident)

    def status_of(self, role: str = "*") -> str:
        """Every status queryable of `role` ('*': of any role)."""
        return f"{self.prefix}/status/{role if role == '*' else check_key_chunk(role, 'role')}/*"

    def stats(self, role: str, ident: str) -> str:
        return self._leaf("stats", role, ident)

    def stats_of(self, role: str) -> str:
        return f"{self.prefix}/stats/{check_key_chunk(role, 'role')}/*"

    def alive(self, role: str, ident: str) -> str:
        return self._leaf("alive", role, ident)

    def alive_of(self, role: str = "*") -> str:
        """Every liveliness token of `role` ('*': of any role)."""
        return f"{self.prefix}/alive/{role if role == '*' else check_key_chunk(role, 'role')}/*"

    def parse_member(self, key: str, kind: str = "alive") -> tuple[str, str] | None:
        """(role, id) of a hdqn/<run>/<kind>/<role>/<id> key of this run, None for anything
        else."""
        head = f"{self.prefix}/{kind}/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        if len(parts) != 2 or not all(_CHUNK.match(part) for part in parts):
            return None
        return parts[0], parts[1]
