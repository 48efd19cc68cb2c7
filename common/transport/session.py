"""Zenoh for every hdqn process: options, sessions, publishers, status, presence.

Every Zenoh subcommand takes the same options (`add_zenoh_arguments`), resolved against the
config by `zenoh_settings`. Precedence, highest first: the command line, then a `--zenoh-config`
JSON5 file where it sets a value, then the `zenoh` config section. `--secure DIR` is the
`--zenoh-config` of the command's role in a directory made by `hdqn secure init` (credentials
and, for the router, access control: `access.py`). Multicast scouting is off unless asked for,
a peer listens on loopback unless told otherwise, and a client waits a bounded time for its
router, so that start order does not matter within that time.

Zenoh's shared memory is off unless `zenoh.shared_memory` asks for it (it decides, whatever a
`--zenoh-config` file says): a process maps and locks every pool it receives from, its
sender's 16 MiB transport pool or a replay server's reply pool, until it exits itself (Zenoh
1.10 never unmaps one), so with it each restart of a peer would grow every other process on
the host by that pool for good.

Client mode (everything through the router) is the default. Peer mode links processes directly
once the router has introduced them; here it lost the first data messages of a publisher while
that link came up, so it is an option, not the default. Either way, what a process has put but
not yet delivered when it closes its session is lost: a sender that must not lose its last
messages keeps its session open until they arrive.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from hdqn.common.config import Config, ConfigError, set_value
from hdqn.common.failures import PortInUse, RouterUnreachable
from hdqn.common.transport import codec
from hdqn.common.transport.access import CONFIG_ROLES, SECURE_ENV, check_guards, config_path
from hdqn.common.transport.keys import Keys, check_key_chunk
from hdqn.common.transport.messages import Sender, Status

DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"
PEER_LISTEN = "tcp/127.0.0.1:0"
MODES = ("client", "peer", "router")
_RETRY_S = 0.25


class ZenohSetupError(RouterUnreachable):
    """A Zenoh session that cannot be opened: the router is not there or refuses this process.
    (A setting Zenoh cannot take is a ConfigError, a listening port in use a PortInUse.)"""


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """The Zenoh options of every networked subcommand; `role` names its file in a secure
    directory (router, replay, learner, actor, or status for read-only tools)."""
    if role not in CONFIG_ROLES:
        raise ValueError(f"role {role!r}: expected one of {', '.join(CONFIG_ROLES)}")
    parser.set_defaults(zenoh_role=role)
    group = parser.add_argument_group("zenoh")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/HOST:7447 (repeatable; default "
                            "zenoh.connect, tcp/127.0.0.1:7447)")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help="endpoint to listen on (repeatable; default zenoh.listen)")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help="a Zenoh JSON5 config file (TLS, access control); the options "
                            "above override it")
    group.add_argument("--secure", metavar="DIR",
                       help=f"a secure run's directory (hdqn secure init): use DIR/{role}.json5, "
                            f"this command's credentials, as --zenoh-config (default "
                            f"${SECURE_ENV} unless --zenoh-config is given)")
    group.add_argument("--mode", choices=("client", "peer"),
                       help="client: through the router; peer: direct links (default zenoh.mode)")
    group.add_argument("--run", metavar="NAME",
                       help="run name; every key lives under hdqn/NAME/ (default run.name)")


@dataclass(frozen=True)
class ZenohSettings:
    """How one process joins the Zenoh network. Empty endpoint tuples mean 'not set here'."""

    run: str
    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str = ""
    multicast_scouting: bool = False
    connect_timeout_s: float = 10.0
    shared_memory: bool = False
    # Set on the command line: win over the file too.
    explicit_connect: bool = False
    explicit_listen: bool = False
    explicit_mode: bool = False
    # The session's own admin space, read-only (a router that reports the port it bound).
    admin_space: bool = False


def zenoh_settings(args: argparse.Namespace, config: Config) -> ZenohSettings:
    """Resolve the Zenoh options against the config; `--run` is also written to `run.name` so
    that the run directory follows it."""
    if getattr(args, "run", None):
        set_value(config, "run.name", args.run)
    check_key_chunk(config.run.name, "run name")
    z = config.zenoh
    connect = tuple(args.connect) if getattr(args, "connect", None) else tuple(z.connect)
    listen = tuple(args.listen) if getattr(args, "listen", None) else tuple(z.listen)
    config_file = getattr(args, "zenoh_config", None) or z.config_file
    secure = getattr(args, "secure", None)
    if not secure and not getattr(args, "zenoh_config", None):
        secure = os.environ.get(SECURE_ENV)  # how docker-compose.secure.yml sets it
    if secure:
        if getattr(args, "zenoh_config", None):
            raise ConfigError("--secure DIR and --zenoh-config FILE: give one of them")
        if getattr(args, "mode", None) == "peer":
            raise ConfigError("--secure runs in client mode: peers would link directly, past "
                              "the router's access control")
        config_file = str(config_path(secure, args.zenoh_role))
        if not Path(config_file).is_file():
            raise ConfigError(f"--secure: no {config_file}; make the directory with "
                              f"`hdqn secure init {secure} --run {config.run.name}`")
        if args.zenoh_role != "router":  # a router routes whatever run its rules name
            check_guards(secure, config.run.name)
    elif config_file and not Path(config_file).is_file():
        raise ConfigError(f"--zenoh-config: no such file {config_file!r}")
    return ZenohSettings(
        run=config.run.name, mode=getattr(args, "mode", None) or z.mode, connect=connect,
        listen=listen, config_file=config_file, multicast_scouting=z.multicast_scouting,
        connect_timeout_s=z.connect_timeout_s, shared_memory=z.shared_memory,
        explicit_connect=bool(getattr(args, "connect", None)),
        explicit_listen=bool(getattr(args, "listen", None)),
        explicit_mode=bool(getattr(args, "mode", None)))


def _insert(zconfig: zenoh.Config, key: str, value: object, what: str) -> None:
    try:
        zconfig.insert_json5(key, json.dumps(value))
    except zenoh.ZError as error:
        raise ConfigError(f"{what} {value!r}: {str(error).split(' at /')[0]}") from None


def session_config(settings: ZenohSettings, mode: str | None = None) -> zenoh.Config:
    """The zenoh.Config for these settings; `mode` forces a mode (the router's)."""
    if settings.config_file:
        try:
            zconfig = zenoh.Config.from_file(settings.config_file)
        except zenoh.ZError as error:
            raise ConfigError(f"Zenoh config {settings.config_file}: "
                              f"{str(error).split(' at /')[0].strip()}") from None
    else:
        zconfig = zenoh.Config()
    file_mode = json.loads(zconfig.get_json("mode"))
    if mode is None:
        mode = settings.mode if settings.explicit_mode or not file_mode else file_mode
    if mode not in MODES:
        raise ConfigError(f"Zenoh mode {mode!r}: expected one of {', '.join(MODES)}")
    _insert(zconfig, "mode", mode, "Zenoh mode")

    file_connect = json.loads(zconfig.get_json("connect/endpoints"))
    if settings.explicit_connect or not (isinstance(file_connect, list) and file_connect):
        _insert(zconfig, "connect/endpoints", list(settings.connect), "connect endpoints")

    file_listen = json.loads(zconfig.get_json("listen/endpoints"))
    if settings.explicit_listen or not isinstance(file_listen, list):
        listen = list(settings.listen)
        if not listen and mode == "peer":
            listen = [PEER_LISTEN]
        if not listen and mode == "router":
            listen = [DEFAULT_ROUTER_LISTEN]
        _insert(zconfig, "listen/endpoints", listen, "listen endpoints")

    if settings.admin_space:
        _insert(zconfig, "adminspace", {"enabled": True,
                                        "permissions": {"read": True, "write": False}},
                "admin space")
    if json.loads(zconfig.get_json("scouting/multicast/enabled")) is None:
        _insert(zconfig, "scouting/multicast/enabled", settings.multicast_scouting,
                "multicast scouting")
    _insert(zconfig, "transport/shared_memory/enabled", settings.shared_memory, "shared memory")
    return zconfig


def open_session(settings: ZenohSettings, mode: str | None = None) -> zenoh.Session:
    """Open a session, retrying a client's connection until `connect_timeout_s` has passed."""
    zconfig = session_config(settings, mode)
    deadline = time.monotonic() + settings.connect_timeout_s
    while True:
        try:
            return zenoh.open(zconfig)
        except zenoh.ZError as error:
            session_mode = json.loads(zconfig.get_json("mode"))
            what = (f"cannot open a Zenoh session (mode {session_mode}, connect "
                    f"{list(settings.connect)}, listen {list(settings.listen)}): "
                    f"{str(error).split(' at /')[0].strip()}")
            if "Address already in use" in str(error):  # waiting would not free it
                raise PortInUse(f"{what}; stop what holds the port, or listen on another "
                                f"(--listen tcp/127.0.0.1:PORT)") from None
            if session_mode == "router":  # it connects to no one: only its endpoints can fail
                raise ConfigError(f"{what}; check --listen (an endpoint of this host) and the "
                                  f"Zenoh config (--zenoh-config, --secure)") from None
            if time.monotonic() >= deadline:
                raise ZenohSetupError(
                    f"{what}; start a router with `hdqn router` (or `hdqn train`), or pass "
                    f"--connect with its endpoint (and --secure with this role's credentials "
                    f"if the run is secure)") from None
        time.sleep(_RETRY_S)


def declare_data_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for data that must not be lost: RELIABLE, and BLOCK when queues are full
    (Zenoh's default DROP loses large messages under load)."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


ADMIN_QUERY_S = 5.0


def listening_locators(session: zenoh.Session) -> list[str]:
    """The endpoints this router session listens on, as bound (port 0 resolved)."""
    key = f"@/{session.zid()}/router"
    for reply in session.get(key, timeout=ADMIN_QUERY_S):
        if reply.ok is not None:
            return list(json.loads(reply.ok.payload.to_bytes())["locators"])
    raise ZenohSetupError(f"the router's admin space ({key}) did not answer in "
                          f"{ADMIN_QUERY_S:.0f} s: its listening port is unknown")


def every_reply(session: zenoh.Session, key: str, timeout_s: float) -> Iterator[bytes]:
    """The payload of every reply to a query of `key`. A queryable may answer in several
    replies on one key (a broadcast's parts), which Zenoh's default consolidation cuts to one."""
    for reply in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is not None:
            yield reply.ok.payload.to_bytes()


def wait_for_subscribers(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Wait until some subscriber matches (what is put before that is lost); says if one does."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def declare_liveliness(session: zenoh.Session, keys: Keys, role: str,
                       ident: str) -> zenoh.LivelinessToken:
    """Announce this process under hdqn/<run>/alive/<role>/<id> for as long as it lives."""
    return session.liveliness().declare_token(keys.alive(role, ident))


class StatusResponder:
    """Answers hdqn/<run>/status/<role>/<id> with the process's counters, on that same key, so
    a status client tells processes apart by the key of each reply."""

    def __init__(self, session: zenoh.Session, keys: Keys, sender: Sender,
                 counters: Callable[[], dict[str, Any]], log: Any,
                 limits: codec.WireLimits = codec.DEFAULT_LIMITS) -> None:
        self.key = keys.status(sender.role, sender.id)
        self.sender, self.counters, self.log, self.limits = sender, counters, log, limits
        self._queryable = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.key, codec.encode(Status(self.sender, self.counters()), self.limits))
        except Exception as error:  # a status reply must never take the process down
            self.log.warning("status reply failed: %s", error)

    def undeclare(self) -> None:
        self._queryable.undeclare()


class AliveWatcher:
    """Follows the liveliness tokens of one role of a run ('*': every role), those already
    there included.

    `on_change(role, ident, joined, alive)` runs on Zenoh's thread, `alive` being how many
    members there are after the change; `members` is the set of (role, id) alive now, bounded
    by `max_members` (a flood of tokens cannot grow it without limit).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, role: str = "*",
                 on_change: Callable[[str, str, bool, int], None] | None = None,
                 max_members: int = 4096) -> None:
        self.keys, self.role, self.max_members = keys, role, max_members
        self.on_change = on_change
        self._members: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._subscriber = session.liveliness().declare_subscriber(
            keys.alive_of(role), self._on_sample, history=True)

    @property
    def members(self) -> set[tuple[str, str]]:
        with self._lock:
            return set(self._members)

    def ids(self) -> set[str]:
        """The ids alive now (of a watcher of one role)."""
        return {ident for _, ident in self.members}

    def _on_sample(self, sample: zenoh.Sample) -> None:
        member = self.keys.parse_member(str(sample.key_expr))
        if member is None:
            return
        joined = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if joined:
                if len(self._members) >= self.max_members or member in self._members:
                    return
                self._members.add(member)
            elif member in self._members:
                self._members.discard(member)
            else:
                return
            alive = len(self._members)
        if self.on_change is not None:
            self.on_change(*member, joined, alive)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


def alive_members(session: zenoh.Session, keys: Keys, role: str = "*",
                  timeout_s: float = 2.0) -> list[tuple[str, str]]:
    """(role, id) of every process of `role` ('*': any) holding a liveliness token now."""
    found = []
    for reply in session.liveliness().get(keys.alive_of(role), timeout=timeout_s):
        if reply.ok is not None:
            member = keys.parse_member(str(reply.ok.key_expr))
            if member:
                found.append(member)
    return found


def status_replies(session: zenoh.Session, keys: Keys, role: str = "*", timeout_s: float = 2.0,
                   ) -> Iterator[tuple[tuple[str, str], dict[str, Any]]]:
    """((role, id), counters) of every status reply of `role` ('*': any) that answers in time,
    named by the key it came on; replies that do not decode are left out. Without access
    control anyone may answer on a process's key, so one key can bring several replies."""
    for reply in session.get(keys.status_of(role), timeout=timeout_s,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        member = keys.parse_member(str(reply.ok.key_expr), "status")
        if member is None:
            continue
        try:
            message = codec.decode(reply.ok.payload.to_bytes(), expected=Status)
        except codec.WireError:
            continue
        yield member, dict(message.counters)


def collect_status(session: zenoh.Session, keys: Keys, role: str = "*",
                   timeout_s: float = 2.0) -> dict[str, dict[str, Any]]:
    """'role/id' -> counters of every status queryable of `role` that answers in time, named
    by the key each reply came on (`status_replies`)."""
    return {"/".join(member): counters
            for member, counters in status_replies(session, keys, role, timeout_s)}


class SharedMemoryPayloads:
    """Large payloads placed in Zenoh's shared memory, so that a process on the same host reads
    them without their bytes crossing a socket; Zenoh itself sends them over the network to a
    process elsewhere, so nothing needs configuring. Without shared memory (`pool_mib` 0, as
    where the sessions have it off, no /dev/shm room, a build without it) payloads stay plain
    bytes."""

    MIN_BYTES = 64 * 2**10

    def __init__(self, pool_mib: int, log: Any) -> None:
        self.provider: Any = None
        self.in_shared_memory = self.as_bytes = 0
        if pool_mib <= 0:
            return
        try:
            self.provider = zenoh.shm.ShmProvider.default_backend(pool_mib * 2**20)
            self._policy = zenoh.shm.GarbageCollect()
        except (AttributeError, zenoh.ZError) as error:
            log.warning("no shared memory for replies (%s); they go as plain bytes", error)

    def wrap(self, data: bytes) -> Any:
        """`data` in a shared-memory buffer, or itself when that cannot be had."""
        if self.provider is not None and len(data) >= self.MIN_BYTES:
            try:
                buffer = self.provider.alloc(len(data), policy=self._policy)
            except zenoh.ZError:  # the pool is full of replies not yet read: plain bytes
                pass
            else:
                buffer[:] = data
                self.in_shared_memory += 1
                return buffer
        self.as_bytes += 1
        return data
