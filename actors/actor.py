"""`hdqn actor`: plays Montezuma's Revenge with local copies of Q1 and Q2 (Acme's actor).

It runs the shared hierarchical loop (Algorithm 1) over `--envs N` environments with batched
inference. "Store transition" means: append to the outgoing D1 segment (each frame sent once) or
D2 batch, published RELIABLE + BLOCK. "updateParams" happens in the learner: the actor asks for
the latest parameters on start and then applies every newer broadcast between steps, along with
the learner's epsilon2 schedule; epsilon1 per goal adapts to the actor's own success rates.

While no replay server is alive the outgoing messages wait in a bounded queue; when that fills,
acting pauses until a replay server returns, so a restart of the server loses no data.
"""

from __future__ import annotations

import argparse
import collections
import threading
import time
import zlib
from typing import Any

import torch
import zenoh

from hdqn.actors.experience import ExperienceWriter
from hdqn.actors.policy import montezuma_loop
from hdqn.common import wire
from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config
from hdqn.common.goals import goal_set
from hdqn.common.health import default_actor_id
from hdqn.common.hierarchy import (
    EpisodeSummary,
)
from hdqn.common.lifecycle import stop_on_signals
from hdqn.common.logs import process_logger
from hdqn.common.montezuma import N_ACTIONS
from hdqn.common.networks import ControllerQ, MetaQ
from hdqn.common.params import unpack_networks
from hdqn.common.zenoh_util import (
    Keys,
    add_zenoh_arguments,
    check_key_chunk,
    declare_data_publisher,
    declare_liveliness,
    open_session,
    zenoh_settings,
)

OUTBOX_LIMIT = 64  # messages held while no replay server is alive
PARAMS_WAIT_S = 10.0
LINGER_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser)
    parser.add_argument("--id", default="",
                        help="actor id (default actor-<hostname>-<pid>: unique per container)")
    parser.add_argument("--envs", type=int, help="environments, inference batched (actor.envs)")
    parser.add_argument("--max-steps", type=int, help="stop after this many env steps")


class Outbox:
    """Publishes data, holding it (bounded) while no replay server is alive."""

    def __init__(self, session: zenoh.Session, keys: Keys, ident: str, log: Any,
                 stop: threading.Event) -> None:
        self.d1 = declare_data_publisher(session, keys.d1(ident))
        self.d2 = declare_data_publisher(session, keys.d2(ident))
        self.log, self.stop = log, stop
        self.pending: collections.deque[tuple[zenoh.Publisher, bytes]] = collections.deque()
        self.replays: set[str] = set()
        self.changed = threading.Condition()
        self.sent = {"d1": 0, "d2": 0}
        self.keys = keys
        self.watch = session.liveliness().declare_subscriber(
            f"{keys.prefix}/alive/replay/*", self._on_replay, history=True)

    def _on_replay(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self.changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self.replays.add(key)
                self.log.info("replay server %s is alive", key.rsplit("/", 1)[-1])
            else:
                self.replays.discard(key)
                self.log.warning("replay server %s left; holding data (at most %d messages)",
                                 key.rsplit("/", 1)[-1], OUTBOX_LIMIT)
            self.changed.notify_all()

    def publish(self, table: str, payload: bytes) -> None:
        publisher = self.d1 if table == "d1" else self.d2
        with self.changed:
            while len(self.pending) >= OUTBOX_LIMIT and not self.replays:
                if self.stop.is_set():
                    return
                self.changed.wait(0.5)
            self.pending.append((publisher, payload))
            if not self.replays:
                return
            while self.pending:
                target, data = self.pending.popleft()
                target.put(data)
                self.sent["d1" if target is self.d1 else "d2"] += 1

    def flush(self, timeout_s: float) -> int:
        """Send what is held if a replay server comes back within the timeout; returns left."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while self.pending and not self.replays and time.monotonic() < deadline:
                self.changed.wait(0.2)
            while self.pending and self.replays:
                target, data = self.pending.popleft()
                target.put(data)
            return len(self.pending)


class Actor:
    """State of one actor process: networks, loop, outgoing data, counters."""

    def __init__(self, config: Config, ident: str, session: zenoh.Session, keys: Keys,
                 stop: threading.Event) -> None:
        self.config, self.ident, self.session, self.keys, self.stop = (
            config, ident, session, keys, stop)
        self.log = process_logger("actor", ident)
        self.sender = wire.Sender(config.run.name, "actor", ident)
        self.limits = wire.WireLimits.from_config(config)
        cfg_m = config.montezuma
        self.goals = goal_set(cfg_m)
        self.controller = ControllerQ(N_ACTIONS, cfg_m.frame_stack).eval()
        self.meta = MetaQ(len(self.goals), cfg_m.frame_stack).eval()
        self.version = 0
        self.epsilon2 = 1.0
        self.phase = 1
        self._incoming: wire.Params | None = None
        self._incoming_lock = threading.Lock()
        self._new_learner = False  # the next parameters are taken whatever their version
        self.params_rejected = 0
        self.outbox = Outbox(session, keys, ident, self.log, stop)
        self.stats_publisher = session.declare_publisher(keys.stats("actor", ident))
        seed = config.run.seed * 10_000 + zlib.crc32(ident.encode()) % 10_000
        self.writer = ExperienceWriter(self.sender, self.limits, config.actor.envs,
                                       config.actor.segment_steps, self.outbox.publish,
                                       self._on_episode)
        self.loop = montezuma_loop(config, self.goals, self.controller, self.meta, self.writer,
                                   lambda _step: self.epsilon2, seed, config.actor.envs)
        self.params_sub = session.declare_subscriber(keys.params, self._on_params)
        self.learner_watch = session.liveliness().declare_subscriber(
            f"{keys.prefix}/alive/learner/*", self._on_learner)
        self.status_q = session.declare_queryable(keys.status("actor", ident), self._on_status)

    # --- parameters -------------------------------------------------------------------
    def _offer(self, message: wire.Params) -> None:
        with self._incoming_lock:
            newest = self._incoming.version if self._incoming else self.version
            if message.version > newest or self._new_learner:
                self._incoming, self._new_learner = message, False

    def _on_learner(self, sample: zenoh.Sample) -> None:
        """A learner restarted from its checkpoint counts versions again from the checkpoint's,
        which may be below what its dead predecessor had broadcast: follow the new one."""
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            with self._incoming_lock:
                self._new_learner = True
            self.log.info("learner %s joined; taking its next parameters", ident)
        else:
            self.log.warning("learner %s left; acting with parameters v%d until one returns",
                             ident, self.version)

    def _on_params(self, sample: zenoh.Sample) -> None:
        try:
            self._offer(wire.decode_params(sample.payload.to_bytes(), self.limits))
        except wire.WireError as error:
            self.params_rejected += 1
            self.log.warning("rejected a parameter broadcast: %s", error)

    def fetch_latest(self, timeout_s: float) -> None:
        """Ask the learner for its newest parameters; retries until the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            for reply in self.session.get(self.keys.params_latest, timeout=2.0):
                if reply.ok is not None:
                    try:
                        self._offer(wire.decode_params(reply.ok.payload.to_bytes(), self.limits))
                    except wire.WireError as error:
                        self.params_rejected += 1
                        self.log.warning("rejected the latest parameters: %s", error)
            if self.apply_params():
                return
            self.stop.wait(0.5)
        self.log.info("no learner answered in %.0f s; acting with initial networks (v0) until "
                      "a broadcast arrives", timeout_s)

    def apply_params(self) -> bool:
        with self._incoming_lock:
            message, self._incoming = self._incoming, None
        if message is None:
            return False
        try:
            unpack_networks(message.arrays, self.controller, self.meta)
        except ValueError as error:
            self.params_rejected += 1
            self.log.warning("parameters v%d do not fit this actor: %s", message.version, error)
            return False
        first, restarted = self.version == 0, message.version < self.version
        self.version, self.epsilon2, self.phase = message.version, message.epsilon2, message.phase
        if first or restarted:
            self.log.info("applied parameters v%d (phase %d, epsilon2 %.3f)%s", self.version,
                          self.phase, self.epsilon2,
                          " from a restarted learner" if restarted else "")
        return True

    # --- episode statistics --------------------------------------------------------
    def _on_episode(self, summary: EpisodeSummary) -> None:
        for event in ("key", "door"):
            if summary.events.get(event):
                self.log.info("episode %d: %s (return %.0f)", summary.episode,
                              "picked up the key" if event == "key" else "opened a door",
                              summary.extrinsic_return)
        values = {"extrinsic_return": summary.extrinsic_return, "steps": summary.steps,
                  "goals_chosen": len(summary.goals_chosen),
                  "goals_reached": len(summary.goals_reached),
                  "key": float(summary.events.get("key", 0) > 0),
                  "door": float(summary.events.get("door", 0) > 0),
                  "param_version": self.version, "epsilon2": self.epsilon2,
                  "env_steps": self.loop.total_steps}
        for goal in range(len(self.goals)):
            values[f"chosen_{goal}"] = summary.goals_chosen.count(goal)
            values[f"reached_{goal}"] = summary.goals_reached.count(goal)
        try:
            self.stats_publisher.put(wire.encode_stats(wire.Stats(self.sender, values)))
        except wire.WireError as error:  # pragma: no cover - our own numbers
            self.log.warning("could not encode episode stats: %s", error)

    # --- status -----------------------------------------------------------------------
    def counters(self) -> dict[str, Any]:
        writer = self.writer
        return {"env_steps": self.loop.total_steps, "episodes": writer.episodes,
                "param_version": self.version, "epsilon2": round(self.epsilon2, 4),
                "phase": self.phase, "envs": len(self.loop.envs),
                "mean_return": writer.mean_return, "goal_success": writer.goal_success,
                "d1_sent": self.outbox.sent["d1"], "d2_sent": self.outbox.sent["d2"],
                "held": len(self.outbox.pending), "params_rejected": self.params_rejected,
                "keys": writer.events.get("key", 0), "doors": writer.events.get("door", 0)}

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(query.key_expr,
                        wire.encode_status(wire.Status(self.sender, self.counters())))
        except Exception as error:  # a status reply must never take the actor down
            self.log.warning("status reply failed: %s", error)

    def run(self, max_steps: int | None) -> None:
        self.fetch_latest(PARAMS_WAIT_S)
        while not self.stop.is_set():
            if max_steps is not None and self.loop.total_steps >= max_steps:
                break
            self.apply_params()
            self.loop.step()

    def _linger(self, timeout_s: float) -> None:
        """Keep the session open until the replay server counts every step this actor sent:
        Zenoh may drop what is still in flight when a session closes."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(f"{self.keys.prefix}/status/replay/*", timeout=1.0):
                try:
                    counters = wire.decode_status(reply.ok.payload.to_bytes(), self.limits)
                    received = int(counters.counters["actors"][self.ident])
                except (AttributeError, KeyError, TypeError, ValueError, wire.WireError):
                    continue
                if received >= self.writer.steps_sent:
                    return
            time.sleep(0.1)
        self.log.warning("stopping before the replay server confirmed all %d steps sent",
                         self.writer.steps_sent)

    def close(self) -> None:
        """Send what is complete and what is held, so a clean stop loses nothing sent."""
        self.writer.flush()
        left = self.outbox.flush(timeout_s=5.0)
        if left:
            self.log.warning("stopping with %d messages never delivered (no replay server)",
                             left)
        else:
            self._linger(timeout_s=LINGER_S)
        for env in self.loop.envs:
            env.close()


def run(args: argparse.Namespace) -> int:
    if args.envs:
        args.overrides = [*args.overrides, f"actor.envs={args.envs}"]
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    ident = check_key_chunk(args.id or default_actor_id(), "--id")
    torch.set_num_threads(config.actor.torch_threads)
    log = process_logger("actor", ident)
    keys = Keys(config.run.name)
    with stop_on_signals() as stop, open_session(settings) as session:
        token = declare_liveliness(session, keys, "actor", ident)
        actor = Actor(config, ident, session, keys, stop)
        log.info("joined run %s with %d env(s), goals %s", config.run.name,
                 config.actor.envs, ", ".join(actor.goals.names))
        try:
            actor.run(args.max_steps)
        finally:
            actor.close()
            token.undeclare()
        log.info("stopping after %d env steps, %d episodes", actor.loop.total_steps,
                 actor.writer.episodes)
    return 0
