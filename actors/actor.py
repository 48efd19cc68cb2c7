"""`hdqn actor`: plays the run's domain with local copies of the networks (Acme's actor).

It runs the one hierarchical loop (Algorithm 1) over `--envs N` environments with batched
inference. "Store transition" means: append to the outgoing D1 segment (each frame sent once)
or D2 batch, published RELIABLE + BLOCK through the `Outbox`, which holds data (bounded) while
no replay server is reachable: none alive, or those alive silent to its status queries for
`actor.replay_silence_s` (a partition between hosts, which the far router's tokens hide).
"updateParams" happens in the learner: the actor asks for the latest parameters on start and
applies newer broadcasts between steps as its `ParameterFollower` decides, along with the
learner's exploration schedule; epsilon1 per goal adapts to the actor's own success rates, its
cap (`adaptive_annealed`) annealed on the run's env steps, which every broadcast carries.

A broadcast's version can lie (anyone may put on `params` in a run without access control):
every few seconds, and whenever a broadcast looks old, the actor compares its version with the
one the live learner reports in its status, and resyncs when it is ahead.
"""

from __future__ import annotations

import argparse
import threading
import time
import zlib
from typing import Any

import torch
import zenoh

from hdqn.actors.env_pool import EnvPool
from hdqn.actors.experience import ExperienceWriter
from hdqn.actors.follower import ParameterFollower
from hdqn.actors.outbox import OUTBOX_LIMIT, Outbox
from hdqn.actors.policy import make_loop, make_networks
from hdqn.common.agents import agent_named
from hdqn.common.algo.loop import EpisodeSummary
from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config
from hdqn.common.domains import make_domain
from hdqn.common.failures import Misfit, ProcessMissing
from hdqn.common.model.networks import pick_device, prepare_torch
from hdqn.common.model.params import unpack_networks
from hdqn.common.runtime import process_logger, stop_on_signals, worth_logging
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys, check_key_chunk, default_actor_id
from hdqn.common.transport.messages import HOLD_INSERTS, Params, Sender, Stats
from hdqn.common.transport.params_parts import ParamsAssembler
from hdqn.common.transport.session import (
    AliveWatcher,
    StatusResponder,
    add_zenoh_arguments,
    declare_data_publisher,
    declare_liveliness,
    every_reply,
    open_session,
    status_replies,
    zenoh_settings,
)

ROLE = "actor"
PARAMS_WAIT_S = 10.0
LINGER_S = 5.0
PACE_EVERY_S = 0.05  # how often a paced actor asks the replay server whether to hold
REACH_EVERY_S = 0.5  # how often an unpaced one asks whether it still answers
PROBE_TIMEOUT_S = 1.0  # a round of status queries waits this long for the replay servers
LIVE_CHECK_S = 5.0  # how often the actor compares its version with the live learner's
LIVE_CHECK_GAP_S = 1.0  # at most one check a second, however many broadcasts look old
QUERY_TIMEOUT_S = 2.0


class ActorMismatch(Misfit):
    """The run's learner trains networks this actor cannot load: another profile, domain,
    agent or frame stack. Acting on would only fill the replay server's rejection counts."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, ROLE)
    parser.add_argument("--id", default="",
                        help="actor id (default actor-<hostname>-<pid>: unique per container)")
    parser.add_argument("--envs", type=int, help="environments, inference batched (actor.envs)")
    parser.add_argument("--env-workers", type=int,
                        help="processes that step the envs, 0: in this one (actor.env_workers)")
    parser.add_argument("--device", help="inference on cpu, cuda or auto (actor.device)")
    parser.add_argument("--max-steps", type=int, help="stop after this many env steps")


class Actor:
    """One actor process: networks, loop, outgoing data, counters."""

    def __init__(self, config: Config, ident: str, session: zenoh.Session, keys: Keys,
                 stop: threading.Event) -> None:
        self.config, self.ident, self.session, self.keys, self.stop = (
            config, ident, session, keys, stop)
        self.log = process_logger(ROLE, ident)
        self.sender = Sender(config.run.name, ROLE, ident)
        self.domain = make_domain(config)
        self.limits = codec.WireLimits.of_run(self.domain.shapes, config.zenoh.max_message_mib)
        seed = config.run.seed * 10_000 + zlib.crc32(ident.encode()) % 10_000
        torch.manual_seed(seed)  # its first steps, before the learner's parameters arrive
        self.agent = agent_named(config.run.agent)
        self.networks = make_networks(self.agent, self.domain, pick_device(config.actor.device))
        self.follower = ParameterFollower()
        self.assembler = ParamsAssembler(self.limits)
        self.epsilon = 1.0
        self.phase = 1
        self.schedule_env_steps = 0  # the learner's count, all actors together: the schedules' step
        self.params_rejected = 0
        self.first_param_version: int | None = None  # what it started acting with
        # Learners and replay servers seen joining and leaving (status: learners, replays).
        self.presence = {role: {"joined": 0, "left": 0} for role in ("learner", "replay")}
        publishers = {"d1": declare_data_publisher(session, keys.d1(ident)),
                      "d2": declare_data_publisher(session, keys.d2(ident))}
        self.paced = config.replay.pacing == "cadence"
        self.outbox = Outbox(lambda table, payload: publishers[table].put(payload), stop,
                             silence_s=config.actor.replay_silence_s, paced=self.paced)
        self.stats_publisher = session.declare_publisher(keys.stats(ROLE, ident))
        self.writer = ExperienceWriter(self.sender, config.actor.envs,
                                       config.actor.segment_steps, self.outbox.publish,
                                       self._on_episode, meta=self.agent.hierarchical)
        self.loop = make_loop(config, self.domain, self.networks, self.writer,
                              lambda _step: self.epsilon, seed, config.actor.envs,
                              env_workers=config.actor.env_workers,
                              schedule_step=lambda: self.schedule_env_steps)
        self.learners = AliveWatcher(session, keys, "learner", self._on_learner)
        self.declared = [
            session.declare_subscriber(keys.params, self._on_params),
            AliveWatcher(session, keys, "replay", self._on_replay),
            self.learners,
            StatusResponder(session, keys, self.sender, self.counters, self.log, self.limits),
        ]
        self._check_now = threading.Event()
        self._closing = threading.Event()
        self._closed = threading.Event()  # the prober asks until close has flushed
        self._prober = threading.Thread(target=self._probe_replays, name="replay-probe",
                                        daemon=True)
        self._live_checker = threading.Thread(target=self._follow_live_learner,
                                              name="live-learner-check", daemon=True)

    # --- parameters -------------------------------------------------------------------
    def _on_replay(self, role: str, ident: str, joined: bool, alive: int) -> None:
        self.outbox.replay_changed(ident, joined)
        self.presence[role]["joined" if joined else "left"] += 1
        if joined:
            self.log.info("replay server %s is alive", ident)
        else:
            self.log.warning("replay server %s left; holding data (at most %d messages)",
                             ident, OUTBOX_LIMIT)

    def _on_learner(self, role: str, ident: str, joined: bool, alive: int) -> None:
        """A learner restarted from its checkpoint counts versions again from the checkpoint's,
        which may be below what its dead predecessor had broadcast: follow the new one."""
        self.presence[role]["joined" if joined else "left"] += 1
        if joined:
            self.assembler.forget()
            self.follower.learner_joined()
            self.log.info("learner %s joined; taking its next parameters", ident)
        else:
            self.log.warning("learner %s left; acting with parameters v%d until one returns",
                             ident, self.follower.version)

    def _join_params(self, payload: bytes, what: str) -> Params | None:
        """The broadcast this part completes, if any."""
        try:
            return self.assembler.add(payload)
        except codec.WireError as error:
            self.params_rejected += 1
            if worth_logging(self.params_rejected):
                self.log.warning("rejected %s (%d rejected so far): %s", what,
                                 self.params_rejected, error)
            return None

    def _on_params(self, sample: zenoh.Sample) -> None:
        message = self._join_params(sample.payload.to_bytes(), "a parameter broadcast's part")
        if message is not None and not self.follower.offer(message):
            self._check_now.set()  # it looks old: is this actor ahead of the live learner?

    def _ask_latest(self) -> None:
        """Offer what the learner answers on params/latest."""
        for payload in every_reply(self.session, self.keys.params_latest, QUERY_TIMEOUT_S):
            message = self._join_params(payload, "a part of the latest parameters")
            if message is not None:
                self.follower.offer(message)

    def fetch_latest(self, timeout_s: float) -> None:
        """Ask the learner for its newest parameters; retries until the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            self._ask_latest()
            if self.apply_params(strict=True):
                return
            self.stop.wait(0.5)
        self.log.info("no learner answered in %.0f s; acting with initial networks (v0) until "
                      "a broadcast arrives", timeout_s)

    def live_learner_version(self) -> int | None:
        """The lowest version the live learner's status replies report, None when it does not
        answer. Without access control anyone may answer on its key too: a forged reply with a
        higher version cannot hide the real one, one with a lower version costs a resync."""
        alive = self.learners.ids()
        versions = [counters.get("param_version") for (_, ident), counters in status_replies(
            self.session, self.keys, "learner", QUERY_TIMEOUT_S) if ident in alive]
        versions = [v for v in versions if type(v) is int and v >= 0]
        return min(versions) if versions else None

    def check_live_learner(self) -> None:
        """Resync when this actor holds a version ahead of the live learner's, as a forged
        broadcast leaves it: every real broadcast would look old from then on."""
        live = self.live_learner_version()
        if live is None:
            return
        held = self.follower.check_live(live)
        if held is not None:
            self.log.warning("parameters v%d are ahead of the live learner's v%d (a forged or "
                             "stale broadcast): resyncing to its parameters", held, live)
            self._ask_latest()

    def _follow_live_learner(self) -> None:
        while not (self.stop.is_set() or self._closing.is_set()):
            self._check_now.wait(LIVE_CHECK_S)
            self._check_now.clear()
            if self.stop.is_set() or self._closing.is_set():
                return
            try:
                self.check_live_learner()
            except zenoh.ZError as error:  # the session is closing, or the router is away
                self.log.debug("live learner check failed: %s", error)
            self._closing.wait(LIVE_CHECK_GAP_S)

    def apply_params(self, strict: bool = False) -> bool:
        """Load the parameters the follower offers, if any. `strict` (the learner's answer at
        start): parameters that do not fit raise ActorMismatch; later broadcasts that do not
        fit (anyone may put on `params` in a run without access control) are counted and
        passed over."""
        message = self.follower.take()
        if message is None:
            return False
        try:
            unpack_networks(message.arrays, self.networks)
        except ValueError as error:
            self.params_rejected += 1
            if strict:
                raise ActorMismatch(
                    f"the learner's parameters v{message.version} do not fit this actor "
                    f"({error}); start it with the run's --profile, --domain, --agent and "
                    f"--set options") from None
            self.log.warning("parameters v%d do not fit this actor: %s", message.version, error)
            return False
        previous = self.follower.version
        self.follower.applied(message)
        if self.first_param_version is None:
            self.first_param_version = message.version
        self.epsilon, self.phase = message.epsilon, message.phase
        self.schedule_env_steps = message.env_steps
        if previous == 0 or message.version < previous:
            self.log.info("applied parameters v%d (phase %d, epsilon %.3f)%s", message.version,
                          self.phase, self.epsilon,
                          " from a restarted learner" if previous else "")
        return True

    # --- episode statistics --------------------------------------------------------
    def _on_episode(self, summary: EpisodeSummary) -> None:
        for event in self.domain.events:
            if summary.events.get(event):
                self.log.info("episode %d: %s (return %.0f)", summary.episode, event,
                              summary.extrinsic_return)
        values = {"extrinsic_return": summary.extrinsic_return, "steps": summary.steps,
                  "goals_chosen": len(summary.goals_chosen),
                  "goals_reached": len(summary.goals_reached),
                  "param_version": self.follower.version, "epsilon": self.epsilon,
                  "env_steps": self.loop.total_steps}
        values.update({event: float(summary.events.get(event, 0) > 0)
                       for event in self.domain.events})
        if self.agent.hierarchical:  # flat DQN's one goal is the task, not an entity
            epsilon1 = self.controller_epsilon()
            for goal in range(self.domain.n_goals):
                values[f"chosen_{goal}"] = summary.goals_chosen.count(goal)
                values[f"reached_{goal}"] = summary.goals_reached.count(goal)
                values[f"epsilon1_{goal}"] = epsilon1[goal]
        self.stats_publisher.put(codec.encode(Stats(self.sender, values)))

    def controller_epsilon(self) -> list[float]:
        """epsilon1 per goal as the controller now explores (flat DQN's one goal: epsilon)."""
        step = self.loop.schedule_step()
        return [self.loop.epsilon1.value(goal, step) for goal in range(self.loop.n_goals)]

    # --- status -----------------------------------------------------------------------
    def counters(self) -> dict[str, Any]:
        writer = self.writer
        counters = {"env_steps": self.loop.total_steps, "episodes": writer.episodes,
                    "param_version": self.follower.version, "epsilon": round(self.epsilon, 4),
                    "schedule_env_steps": self.schedule_env_steps,
                    "phase": self.phase, "envs": len(self.loop.envs),
                    "mean_return": writer.mean_return, "goal_success": writer.goal_success,
                    "d1_sent": self.outbox.sent["d1"], "d2_sent": self.outbox.sent["d2"],
                    "d1_sent_into_silence": self.outbox.sent_into_silence["d1"],
                    "d2_sent_into_silence": self.outbox.sent_into_silence["d2"],
                    "d1_steps_sent": writer.steps_sent,
                    "d2_transitions_sent": writer.transitions_sent,
                    "held": self.outbox.held, "holding": self.outbox.holding,
                    "held_s": round(self.outbox.held_s, 3),
                    "silent_s": round(self.outbox.silent_s, 3),
                    "no_replay_s": round(self.outbox.no_replay_s, 3),
                    "params_rejected": self.params_rejected,
                    "params_incomplete": self.assembler.incomplete,
                    "resyncs": self.follower.resyncs,
                    "learners": {"alive": len(self.learners.ids()),
                                 **self.presence["learner"]},
                    "replays": {"alive": len(self.outbox.replays),
                                "unreachable": len(self.outbox.unreachable),
                                "went_unreachable": self.outbox.went_unreachable,
                                **self.presence["replay"]}}
        if self.agent.hierarchical:
            counters["epsilon1"] = {name: round(value, 4) for name, value in
                                    zip(self.domain.goal_names, self.controller_epsilon(),
                                        strict=True)}
        if self.first_param_version is not None:
            counters["first_param_version"] = self.first_param_version
        counters.update({f"{event}s": writer.events.get(event, 0)
                         for event in self.domain.events})
        return counters

    def _probe_replays(self) -> None:
        """Ask every replay server's status, many times a second when paced (whether to hold:
        `replay.pacing = cadence`), else twice a second, so that a server alive by its token
        but cut off is found unreachable by its silence (`actor.replay_silence_s`)."""
        every = PACE_EVERY_S if self.paced else REACH_EVERY_S
        while not self._closed.wait(every):
            try:
                answers = {ident: counters.get(HOLD_INSERTS) is True for (_, ident), counters
                           in status_replies(self.session, self.keys, "replay",
                                             PROBE_TIMEOUT_S)}
            except zenoh.ZError as error:  # the router is away: no server answers
                self.log.debug("replay probe failed: %s", error)
                answers = {}
            back, silent = self.outbox.probed(answers)
            for ident in silent:
                self.log.warning("replay server %s is alive but has not answered for %.1f s: "
                                 "unreachable; holding data (at most %d messages)", ident,
                                 self.outbox.silence_s, OUTBOX_LIMIT)
            for ident in back:
                self.log.info("replay server %s answers again; sending the %d messages held",
                              ident, self.outbox.held)

    def run(self, max_steps: int | None) -> None:
        self._prober.start()
        self.fetch_latest(PARAMS_WAIT_S)
        if not self.outbox.replays:
            self.log.warning("no replay server alive in run %s: holding data (at most %d "
                             "messages, then acting pauses) until one joins; start one with "
                             "`hdqn replay --run %s`, or check --run and --connect",
                             self.keys.run, OUTBOX_LIMIT, self.keys.run)
        self._live_checker.start()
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
            for _, counters in status_replies(self.session, self.keys, "replay", 1.0):
                try:
                    received = int(counters["actors"][self.ident])
                except (KeyError, TypeError, ValueError):
                    continue
                if received >= self.writer.steps_sent:
                    return
            time.sleep(0.1)
        self.log.warning("stopping before the replay server confirmed all %d steps sent",
                         self.writer.steps_sent)

    def close(self) -> int:
        """Send what is complete and what is held, so a clean stop loses nothing sent; the
        count of messages no replay server took."""
        self._closing.set()
        self._check_now.set()
        if self._live_checker.is_alive():
            self._live_checker.join(timeout=2 * QUERY_TIMEOUT_S)
        self.writer.flush()
        left = self.outbox.flush(timeout_s=5.0)
        if not left:
            self._linger(timeout_s=LINGER_S)
        self._closed.set()
        if self._prober.is_alive():
            self._prober.join(timeout=2 * PROBE_TIMEOUT_S)
        self.loop.close()
        return left


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args, {"envs": "actor.envs", "env_workers": "actor.env_workers",
                                     "device": "actor.device"})
    settings = zenoh_settings(args, config)
    ident = check_key_chunk(args.id or default_actor_id(), "--id")
    prepare_torch(config.actor.torch_threads)
    log = process_logger(ROLE, ident)
    keys = Keys(config.run.name)
    with stop_on_signals() as stop, open_session(settings) as session:
        token = declare_liveliness(session, keys, ROLE, ident)
        actor = Actor(config, ident, session, keys, stop)
        envs = actor.loop.envs
        log.info("joined run %s (%s on %s) with %d env(s) %s, goals %s", config.run.name,
                 config.run.agent, actor.domain.name, config.actor.envs,
                 f"in worker processes {envs.pids}" if isinstance(envs, EnvPool)
                 else "in this process", ", ".join(actor.domain.goal_names))
        try:
            actor.run(args.max_steps)
        finally:
            undelivered = actor.close()
            token.undeclare()
        log.info("stopping after %d env steps, %d episodes", actor.loop.total_steps,
                 actor.writer.episodes)
    if undelivered:
        raise ProcessMissing(f"stopped with {undelivered} messages never delivered: no replay "
                             f"server of run {config.run.name} was alive to take them; start "
                             f"one with `hdqn replay --run {config.run.name}`, or check --run "
                             f"and --connect")
    return 0
