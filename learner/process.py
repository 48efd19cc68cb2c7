"""`hdqn learner`: the Zenoh shell (`LearnerProcess`) around the `Learner` core.

Fetcher threads keep sample queries in flight per table (the replay server's rate limiter
answers only as Algorithm 1's cadence allows); the main loop counts experience from their
answers, updates each network on every batch that comes while it learns, publishes
parameters (and priorities, under prioritized replay), checkpoints, and writes metrics. It
answers `params/latest` for actors that join late and status on its own key, follows the actors
alive and gathers their episode statistics. A second learner on a run is refused.
"""

from __future__ import annotations

import argparse
import os
import threading
import time
from typing import Any

import numpy as np
import torch
import zenoh

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config, ConfigError
from hdqn.common.domains import make_domain
from hdqn.common.failures import AlreadyRunning
from hdqn.common.model.checkpoint import (
    CheckpointError,
    check_fits,
    load_newest_sound,
    save_checkpoint,
)
from hdqn.common.model.networks import pick_device, prepare_torch
from hdqn.common.runtime import process_logger, stop_on_signals
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    PriorityUpdate,
    ReplayProgress,
    Sender,
    Shapes,
    Stats,
)
from hdqn.common.transport.params_parts import split_params
from hdqn.common.transport.session import (
    AliveWatcher,
    StatusResponder,
    add_zenoh_arguments,
    alive_members,
    collect_status,
    declare_data_publisher,
    declare_liveliness,
    open_session,
    zenoh_settings,
)
from hdqn.common.transport.shared_tables import shared_directory
from hdqn.learner.core import EpisodeStats, Figures, Learner
from hdqn.learner.fetcher import DeviceMover, Fetcher, SharedTables
from hdqn.learner.metrics import Metrics, PaceWatch

ROLE = "learner"
LOG_EVERY_S = 30.0
SUMMARY_EVERY_S = 1.0
RATE_EVERY_S = 5.0
PRIORITY_EPSILON = 1e-3  # keeps every item sampleable


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, ROLE)
    parser.add_argument("--id", default="0", help="learner id (default 0)")
    parser.add_argument("--device", help="cpu, cuda or auto (default learner.device)")
    parser.add_argument("--max-updates", type=int, help="stop after this many updates in all")


class LearnerProcess:
    def __init__(self, config: Config, ident: str, session: zenoh.Session, keys: Keys,
                 stop: threading.Event, device: torch.device) -> None:
        self.config, self.ident, self.session, self.keys, self.stop = (
            config, ident, session, keys, stop)
        self.log = process_logger(ROLE, ident)
        self.sender = Sender(config.run.name, ROLE, ident)
        self.domain = make_domain(config)
        self.limits = codec.WireLimits.of_run(self.domain.shapes, config.zenoh.max_message_mib)
        self.core = Learner(config, self.domain, device)
        self.checkpoint_dir = config.run.directory() / "checkpoints"
        self.resumed_from: dict[str, Any] = {}  # the checkpoint's file name and counters
        self._resume()
        self.metrics = Metrics(config.run.directory() / "metrics")
        goal_names = self.domain.goal_names if self.core.agent.hierarchical else ()
        self.episodes = EpisodeStats(goal_names, self.domain.events)
        self.stats_rejected = 0
        self.updates_per_s = 0.0
        self.prioritized = config.replay.sampler == "prioritized"
        self.publisher = declare_data_publisher(session, keys.params)
        self.priority_publisher = (declare_data_publisher(session, keys.priorities(ident))
                                   if self.prioritized else None)
        self._latest: list[bytes] = []  # the newest broadcast's parts
        self._lock = threading.Lock()  # the latest parameters, progress and episode stats
        self._progress: dict[str, ReplayProgress] = {}
        lc = config.learner
        shared = shared_tables(config, self.domain.shapes, device)
        move = DeviceMover(device) if shared is not None and device.type == "cuda" else None
        self.fetchers = {learner.table: Fetcher(
            session, keys, self.sender, learner.table, lc.batch_size, lc.prefetch, self.limits,
            stop, self.log, self._on_progress, wanted=lambda name=name: self.core.wants(name),
            shared=shared, move=move, query_transitions=lc.query_transitions)
            for name, learner in self.core.update_steps.items()}
        self.pace = PaceWatch()
        self._pace_thread = threading.Thread(target=self._watch_pace, name="pace-watch",
                                             daemon=True)
        self.declared = [
            session.declare_queryable(keys.params_latest, self._on_latest),
            StatusResponder(session, keys, self.sender, self.counters, self.log, self.limits),
            session.declare_subscriber(keys.stats_of("actor"), self._on_stats),
        ]
        self.actors = AliveWatcher(session, keys, "actor", self._on_actor)

    # --- checkpoints -----------------------------------------------------------------
    def _resume(self) -> None:
        found = load_newest_sound(self.checkpoint_dir)
        if found is None:
            self.log.info("no checkpoint in %s: starting fresh", self.checkpoint_dir)
            return
        path, state, damaged = found
        if damaged:  # one line: which files were skipped, why, and what is used instead
            self.log.warning("skipped %d damaged checkpoint(s): %s; resuming from %s instead",
                             len(damaged), "; ".join(why for _, why in damaged), path)
        check_fits(state, path, goal_names=self.domain.goal_names,
                   networks={name: step.online for name, step in self.core.update_steps.items()},
                   optimizer=self.config.learner.optimizer)
        self.core.resume(state)
        self.resumed_from = {"checkpoint": path.name, "fallbacks": len(damaged),
                             "damaged": ", ".join(bad.name for bad, _ in damaged),
                             "param_version": self.core.version,
                             "env_steps": self.core.env_steps,
                             **{f"{name}_updates": learner.updates
                                for name, learner in self.core.update_steps.items()}}
        self.log.info("resumed from %s: %s, parameter v%d, %d env steps", path,
                      self._updates_text(), self.core.version, self.core.env_steps)

    def _updates_text(self) -> str:
        """e.g. '272 controller / 271 meta updates'."""
        return " / ".join(f"{learner.updates} {name}"
                          for name, learner in self.core.update_steps.items()) + " updates"

    def checkpoint(self) -> None:
        path = save_checkpoint(self.checkpoint_dir, **self.core.checkpoint_state())
        self.log.info("checkpoint %s (v%d, %s)", path, self.core.version,
                      self._updates_text())

    # --- Zenoh callbacks -----------------------------------------------------------------
    def _on_progress(self, server: str, progress: ReplayProgress) -> None:
        with self._lock:
            self._progress[server] = progress

    def _on_latest(self, query: zenoh.Query) -> None:
        with self._lock:
            parts = self._latest
        for part in parts:
            query.reply(self.keys.params_latest, part)

    def _on_actor(self, role: str, ident: str, joined: bool, alive: int) -> None:
        self.log.info("actor %s %s (%d alive)", ident, "joined" if joined else "left", alive)

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            message = codec.decode(sample.payload.to_bytes(), self.limits, Stats)
        except codec.WireError as error:
            self.stats_rejected += 1
            self.log.debug("rejected actor stats: %s", error)
            return
        with self._lock:
            self.episodes.add(message.values)

    def counters(self) -> dict[str, Any]:
        counters = self.core.counters()
        counters.update({"actors": len(self.actors.members),
                         "updates_per_s": round(self.updates_per_s, 2),
                         "stats_rejected": self.stats_rejected})
        if self.resumed_from:
            counters["resumed_from"] = self.resumed_from
        for table, fetcher in self.fetchers.items():
            counters[f"{table}_waiting"] = fetcher.batches.qsize()
            counters[f"{table}_not_ready"] = fetcher.not_ready[:200]
            counters[f"{table}_replies_rejected"] = fetcher.replies_rejected
            counters[f"{table}_gathered"] = fetcher.gathered
            counters[f"{table}_raced"] = fetcher.raced
            counters[f"{table}_fell_back"] = fetcher.fell_back[:200]
        return counters

    # --- what the core decides ------------------------------------------------------------
    def broadcast(self) -> None:
        parts = split_params(self.core.params(self.sender), self.limits)
        with self._lock:
            self._latest = parts
        for part in parts:
            self.publisher.put(part)

    def _send_priorities(self, table: str, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Proportional prioritization: the new priority of an item is its |TD error|."""
        message = PriorityUpdate(self.sender, table, np.asarray(indices, np.int64),
                                 np.asarray(td_errors, np.float32) + PRIORITY_EPSILON)
        self.priority_publisher.put(codec.encode(message, self.limits))

    def _record(self, figures: Figures) -> None:
        if figures.updates % 10 == 1:  # the first update's figures, then every tenth
            self.metrics.scalars(figures.updates, {
                f"{figures.name}/loss": figures.loss, f"{figures.name}/mean_q": figures.mean_q,
                f"{figures.name}/grad_norm": figures.grad_norm})

    def _summarise(self) -> None:
        with self._lock:
            progress, self._progress = self._progress, {}
            episodes = self.episodes.summarise(self.core.version)
        for server, seen in progress.items():
            self.core.observe(server, seen)
        if episodes:
            self.metrics.scalars(self.core.env_steps, episodes)
            self.metrics.flush()  # `hdqn plot` of a run in progress sees the last second

    def _watch_pace(self) -> None:
        """The cadence as the replay server measures it and the actors' time held, into the
        metrics every few seconds."""
        while not self.stop.wait(RATE_EVERY_S):
            try:
                status = collect_status(self.session, self.keys, timeout_s=2.0)
            except zenoh.ZError as error:  # the session is closing, or the router is away
                self.log.debug("pace watch: %s", error)
                continue
            values = self.pace.scalars(status, time.monotonic())
            if values:
                self.metrics.scalars(self.core.env_steps, values)

    def _write_progress(self) -> None:
        self.metrics.scalars(self.core.env_steps, {
            **self.core.progress_scalars(), "learner/updates_per_s": self.updates_per_s})

    # --- the loop ------------------------------------------------------------------------
    def run(self, max_updates: int | None) -> None:
        core = self.core
        self._pace_thread.start()
        self.broadcast()
        self.log.info("broadcast parameters v%d; waiting for experience", core.version)
        last_summary = last_log = last_rate = time.monotonic()
        rate_from = core.updates
        started_learning = False
        while not self.stop.is_set():
            now = time.monotonic()
            if now - last_summary >= SUMMARY_EVERY_S:
                self._summarise()
                last_summary = now
            if max_updates is not None and core.updates >= max_updates:
                break
            did = 0
            for name, learner in core.update_steps.items():
                if not core.wants(name):
                    continue
                batch = self.fetchers[learner.table].take()
                if batch is None:
                    continue
                try:
                    figures = core.train(name, batch)
                except FloatingPointError as error:
                    self.log.warning("skipped a %s batch: %s", name, error)
                    continue
                did += 1
                if self.prioritized:
                    self._send_priorities(learner.table, batch.indices, figures.td_errors)
                self._record(figures)
            if did and not started_learning:
                started_learning = True
                self.log.info("learning started at %d env steps", core.env_steps)
            if core.broadcast_due():
                self.broadcast()
            if now - last_rate >= RATE_EVERY_S:
                self.updates_per_s = (core.updates - rate_from) / (now - last_rate)
                rate_from, last_rate = core.updates, now
                self._write_progress()
            if core.checkpoint_due():
                self.checkpoint()
                self.metrics.flush()
            if now - last_log >= LOG_EVERY_S:
                self.log.info("%s, v%d, %d env steps, %.1f updates/s", self._updates_text(),
                              core.version, core.env_steps, self.updates_per_s)
                last_log = now
            if not did:
                self.stop.wait(0.005)

    def close(self) -> None:
        self.stop.set()
        if self._pace_thread.is_alive():
            self._pace_thread.join(timeout=5.0)  # it writes metrics
        self.checkpoint()
        self._summarise()
        self._write_progress()
        self.metrics.close()
        for fetcher in self.fetchers.values():
            fetcher.join(timeout_s=12.0)


def shared_tables(config: Config, shapes: Shapes, device: torch.device) -> SharedTables | None:
    """The replay server's shared tables as this learner maps them (`learner.shared_tables`);
    a CUDA learner gathers into pinned memory."""
    directory = shared_directory(config)
    if not config.learner.shared_tables or directory is None:
        return None
    allocate = None
    if device.type == "cuda":
        def allocate(shape: tuple[int, ...]) -> np.ndarray:
            return torch.empty(shape, dtype=torch.uint8, pin_memory=True).numpy()
    return SharedTables(directory, config.run.name, shapes, allocate)


def learner_threads(config: Config, device: torch.device) -> int:
    """`learner.torch_threads`, where 0 means: every core this process may use when it
    computes on the CPU and actors are paced (they wait while it works), otherwise one."""
    if config.learner.torch_threads:
        return config.learner.torch_threads
    if device.type == "cpu" and config.replay.pacing == "cadence":
        return len(os.sched_getaffinity(0))
    return 1


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args, {"device": "learner.device"})
    settings = zenoh_settings(args, config)
    log = process_logger(ROLE, args.id)
    try:
        device = pick_device(config.learner.device)
    except ValueError as error:  # e.g. cuda asked for on a host without a GPU
        raise ConfigError(f"--device: {error}") from None
    prepare_torch(learner_threads(config, device))
    keys = Keys(config.run.name)
    with stop_on_signals() as stop, open_session(settings) as session:
        rivals = [ident for _, ident in alive_members(session, keys, ROLE)]
        if rivals:
            raise AlreadyRunning(
                f"run {config.run.name} already has a learner ({', '.join(rivals)}); refusing "
                f"to start a second one that would fight it over the parameters: stop that "
                f"one first, or give this one another --run")
        token = declare_liveliness(session, keys, ROLE, args.id)
        try:
            learner = LearnerProcess(config, args.id, session, keys, stop, device)
        except CheckpointError as error:  # the message says what to do about it here
            raise CheckpointError(
                f"cannot resume: {error}; move the checkpoints out of "
                f"{config.run.directory() / 'checkpoints'} to start afresh, or give this "
                f"run another --run or run.run_dir") from None
        log.info("%s learning on %s with %d torch threads, pacing %s; goals %s",
                 config.run.agent, device, torch.get_num_threads(), config.replay.pacing,
                 ", ".join(learner.domain.goal_names))
        try:
            learner.run(args.max_updates)
        finally:
            learner.close()
            token.undeclare()
    return 0
