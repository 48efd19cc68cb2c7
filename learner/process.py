"""`hdqn learner`: pulls minibatches of D1 and D2, updates Q1 and Q2, broadcasts parameters.

Sample queries are kept in flight by a few fetcher threads per table, so a decoded batch is
usually waiting when the network is ready for it. Updates follow the experience: each network
makes at most `updates_per_env_step` updates per environment step inserted into D1 (counted from
the replay server's status), and the replay server's own rate limiter has the last word.
Parameters go out every `broadcast_every` updates with a version and the epsilon2 schedule;
`params/latest` answers actors that join late. Checkpoints hold everything needed to resume.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from hdqn.common import wire
from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config, to_dict
from hdqn.common.goals import GoalMasks, goal_set
from hdqn.common.hierarchy import LinearSchedule
from hdqn.common.lifecycle import stop_on_signals
from hdqn.common.logs import process_logger
from hdqn.common.networks import pick_device
from hdqn.common.params import pack_networks
from hdqn.common.zenoh_util import (
    Keys,
    add_zenoh_arguments,
    alive_members,
    declare_data_publisher,
    declare_liveliness,
    open_session,
    zenoh_settings,
)
from hdqn.learner.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from hdqn.learner.dqn import ControllerLearner, MetaLearner

ROLE = "learner"
STATUS_POLL_S = 1.0
NOT_READY_BACKOFF_S = 0.2
LOG_EVERY_S = 30.0
MAX_TRACKED_ACTORS = 4096  # alive actors remembered for the log and status, at most
REPLAY_SEEN = "replay_inserted."  # checkpoint counter prefix: D1 inserts already counted
PRIORITY_EPSILON = 1e-3  # keeps every item sampleable


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser)
    parser.add_argument("--id", default="0", help="learner id (default 0)")
    parser.add_argument("--device", help="cpu, cuda or auto (default learner.device)")
    parser.add_argument("--max-updates", type=int, help="stop after this many controller updates")


class Fetcher:
    """Keeps `in_flight` sample queries of one table outstanding; batches wait, bounded."""

    def __init__(self, session: zenoh.Session, keys: Keys, sender: wire.Sender, table: str,
                 batch_size: int, in_flight: int, limits: wire.WireLimits,
                 stop: threading.Event, log: Any) -> None:
        self.session, self.keys, self.sender, self.table = session, keys, sender, table
        self.batch_size, self.limits, self.stop, self.log = batch_size, limits, stop, log
        self.batches: queue.Queue[dict[str, np.ndarray]] = queue.Queue(maxsize=in_flight)
        self.not_ready = ""
        self.failures = 0
        self.received = 0
        self._ids = itertools.count()
        self.threads = [threading.Thread(target=self._fetch, name=f"fetch-{table}-{i}",
                                         daemon=True) for i in range(in_flight)]
        for thread in self.threads:
            thread.start()

    def _fetch(self) -> None:
        while not self.stop.is_set():
            request = wire.SampleRequest(self.sender, self.table, self.batch_size,
                                         next(self._ids))
            try:
                replies = self.session.get(self.keys.sample, timeout=10.0,
                                           payload=wire.encode_sample_request(request))
                got = None
                for reply in replies:
                    if reply.ok is not None:
                        got = wire.decode(reply.ok.payload.to_bytes(), self.limits)
            except (zenoh.ZError, wire.WireError) as error:
                self.failures += 1
                self.log.warning("sample query on %s failed: %s", self.table, error)
                self.stop.wait(1.0)
                continue
            if isinstance(got, wire.SampleReply):
                self.not_ready = ""
                self.received += 1
                while not self.stop.is_set():
                    try:
                        self.batches.put(got.batch, timeout=0.5)
                        break
                    except queue.Full:
                        continue
            else:
                self.not_ready = got.reason if isinstance(got, wire.NotReady) else "no reply"
                self.stop.wait(NOT_READY_BACKOFF_S)

    def take(self) -> dict[str, np.ndarray] | None:
        try:
            return self.batches.get_nowait()
        except queue.Empty:
            return None


class Metrics:
    """TensorBoard and CSV under <run_dir>/metrics, one row per scalar."""

    def __init__(self, directory: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        directory.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(directory))
        new = not (directory / "scalars.csv").exists()
        self.csv_file = open(directory / "scalars.csv", "a", newline="")  # noqa: SIM115
        self.csv = csv.writer(self.csv_file)
        if new:
            self.csv.writerow(["wall_time", "step", "tag", "value"])
        self.lock = threading.Lock()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        now = time.time()
        with self.lock:
            for tag, value in values.items():
                self.writer.add_scalar(tag, value, step, walltime=now)
                self.csv.writerow([f"{now:.3f}", step, tag, f"{value:.6g}"])

    def flush(self) -> None:
        with self.lock:
            self.writer.flush()
            self.csv_file.flush()

    def close(self) -> None:
        with self.lock:
            self.writer.close()
            self.csv_file.close()


class Learner:
    def __init__(self, config: Config, ident: str, session: zenoh.Session, keys: Keys,
                 stop: threading.Event, device: torch.device) -> None:
        self.config, self.ident, self.session, self.keys, self.stop = (
            config, ident, session, keys, stop)
        self.log = process_logger(ROLE, ident)
        self.sender = wire.Sender(config.run.name, ROLE, ident)
        self.limits = wire.WireLimits.from_config(config)
        self.goals = goal_set(config.montezuma)
        masks = GoalMasks(self.goals)
        lc = config.learner
        self.controller = ControllerLearner(lc, n_goals=len(self.goals), device=device,
                                            mask_builder=masks.masks,
                                            frame_stack=config.montezuma.frame_stack)
        self.meta = MetaLearner(lc, n_goals=len(self.goals), device=device,
                                frame_stack=config.montezuma.frame_stack)
        ex = config.exploration
        self.epsilon2_schedule = LinearSchedule(ex.epsilon_start, ex.epsilon_end,
                                                ex.anneal_steps, hold=ex.phase1_steps)
        self.env_steps = 0
        self.version = 0
        self._replay_seen: dict[str, int] = {}
        self.run_dir = config.run.directory()
        self.checkpoint_dir = self.run_dir / "checkpoints"
        self._resume()
        self.metrics = Metrics(self.run_dir / "metrics")
        self.publisher = declare_data_publisher(session, keys.params)
        self.prioritized = config.replay.sampler == "prioritized"
        self.priority_publisher = (declare_data_publisher(session, keys.priorities(ident))
                                   if self.prioritized else None)
        self._latest = b""
        self._latest_lock = threading.Lock()
        self.episode_stats: list[dict[str, float]] = []
        self._stats_lock = threading.Lock()
        self.stats_rejected = 0
        self.skipped_batches = 0
        self.updates_per_s = 0.0
        self.fetchers = {
            "d1": Fetcher(session, keys, self.sender, "d1", lc.batch_size, lc.prefetch,
                          self.limits, stop, self.log),
            "d2": Fetcher(session, keys, self.sender, "d2", lc.batch_size, lc.prefetch,
                          self.limits, stop, self.log)}
        self.latest_q = session.declare_queryable(keys.params_latest, self._on_latest)
        self.status_q = session.declare_queryable(keys.status(ROLE, ident), self._on_status)
        self.stats_sub = session.declare_subscriber(f"{keys.prefix}/stats/actor/*",
                                                    self._on_stats)
        self.actors: set[str] = set()
        self.actors_watch = session.liveliness().declare_subscriber(
            f"{keys.prefix}/alive/actor/*", self._on_actor, history=True)

    # --- checkpoints -----------------------------------------------------------------
    def _resume(self) -> None:
        path = latest_checkpoint(self.checkpoint_dir)
        if path is None:
            self.log.info("no checkpoint in %s: starting fresh", self.checkpoint_dir)
            return
        state = load_checkpoint(path, goal_names=self.goals.names)
        self.controller.load_state_dict(state["controller"])
        self.meta.load_state_dict(state["meta"])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.version = int(counters["param_version"])
        # Without these a replay server that kept running would have its inserts counted twice.
        self._replay_seen = {name[len(REPLAY_SEEN):]: int(value)
                             for name, value in counters.items() if name.startswith(REPLAY_SEEN)}
        self.log.info("resumed from %s: %d controller / %d meta updates, parameter v%d, "
                      "%d env steps", path, self.controller.updates, self.meta.updates,
                      self.version, self.env_steps)

    def checkpoint(self) -> Path:
        path = save_checkpoint(
            self.checkpoint_dir, controller=self.controller.state_dict(),
            meta=self.meta.state_dict(),
            counters={"env_steps": self.env_steps, "param_version": self.version,
                      "controller_updates": self.controller.updates,
                      "meta_updates": self.meta.updates,
                      **{f"{REPLAY_SEEN}{ident}": seen
                         for ident, seen in self._replay_seen.items()}},
            schedule={"phase": self.phase, "epsilon2": self.epsilon2},
            config=to_dict(self.config), goal_names=self.goals.names)
        self.log.info("checkpoint %s (v%d, %d controller updates)", path, self.version,
                      self.controller.updates)
        return path

    # --- schedule ----------------------------------------------------------------------
    @property
    def phase(self) -> int:
        return 1 if self.env_steps < self.config.exploration.phase1_steps else 2

    @property
    def epsilon2(self) -> float:
        return float(self.epsilon2_schedule(self.env_steps))

    def poll_replay(self) -> None:
        """Count env steps from the replay servers' D1 insert totals (robust to restarts)."""
        try:
            replies = list(self.session.get(f"{self.keys.prefix}/status/replay/*", timeout=1.0))
        except zenoh.ZError:
            return
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                status = wire.decode_status(reply.ok.payload.to_bytes(), self.limits)
                inserted = int(status.counters["d1"]["inserted"])
            except (wire.WireError, KeyError, TypeError, ValueError):
                continue
            seen = self._replay_seen.get(status.sender.id, 0)
            # A restarted server counts again from its snapshot (or 0): take only the growth.
            self.env_steps += inserted - seen if inserted >= seen else inserted
            self._replay_seen[status.sender.id] = inserted

    # --- parameters --------------------------------------------------------------------
    def broadcast(self) -> None:
        self.version += 1
        message = wire.Params(
            self.sender, self.version,
            pack_networks(self.controller.online, self.meta.online,
                          self.config.learner.broadcast_dtype),
            epsilon2=self.epsilon2, phase=self.phase, env_steps=self.env_steps,
            updates=self.controller.updates + self.meta.updates)
        payload = wire.encode_params(message, self.limits)
        with self._latest_lock:
            self._latest = payload
        self.publisher.put(payload)

    def _send_priorities(self, tag: str, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Proportional prioritization: the new priority of an item is its |TD error|."""
        message = wire.PriorityUpdate(self.sender, "d1" if tag == "controller" else "d2",
                                      np.asarray(indices, np.int64),
                                      np.asarray(td_errors, np.float32) + PRIORITY_EPSILON)
        self.priority_publisher.put(wire.encode_priority_update(message, self.limits))

    def _on_latest(self, query: zenoh.Query) -> None:
        with self._latest_lock:
            payload = self._latest
        if payload:
            query.reply(self.keys.params_latest, payload)

    # --- observability ------------------------------------------------------------------
    def _on_actor(self, sample: zenoh.Sample) -> None:
        ident = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            if len(self.actors) < MAX_TRACKED_ACTORS:
                self.actors.add(ident)
            self.log.info("actor %s joined (%d alive)", ident, len(self.actors))
        else:
            self.actors.discard(ident)
            self.log.info("actor %s left (%d alive)", ident, len(self.actors))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        try:
            message = wire.decode_stats(sample.payload.to_bytes(), self.limits)
        except wire.WireError as error:
            self.stats_rejected += 1
            self.log.debug("rejected actor stats: %s", error)
            return
        with self._stats_lock:
            if len(self.episode_stats) < 10_000:
                self.episode_stats.append(dict(message.values))

    def counters(self) -> dict[str, Any]:
        return {"updates": self.controller.updates, "controller_updates": self.controller.updates,
                "meta_updates": self.meta.updates, "param_version": self.version,
                "env_steps": self.env_steps, "phase": self.phase, "actors": len(self.actors),
                "epsilon2": round(self.epsilon2, 4), "updates_per_s": round(self.updates_per_s, 2),
                "d1_waiting": self.fetchers["d1"].batches.qsize(),
                "d2_waiting": self.fetchers["d2"].batches.qsize(),
                "d1_not_ready": self.fetchers["d1"].not_ready[:200],
                "d2_not_ready": self.fetchers["d2"].not_ready[:200],
                "stats_rejected": self.stats_rejected, "skipped_batches": self.skipped_batches}

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.keys.status(ROLE, self.ident),
                        wire.encode_status(wire.Status(self.sender, self.counters()),
                                           self.limits))
        except Exception as error:  # a status reply must never take the learner down
            self.log.warning("status reply failed: %s", error)

    def _log_episodes(self) -> None:
        with self._stats_lock:
            stats, self.episode_stats = self.episode_stats, []
        if not stats:
            return
        mean = {key: float(np.mean([s.get(key, 0.0) for s in stats]))
                for key in ("extrinsic_return", "steps", "goals_chosen", "goals_reached", "key",
                            "door")}
        lag = float(np.mean([self.version - s.get("param_version", 0.0) for s in stats]))
        values = {f"actors/{k}": v for k, v in mean.items()}
        values["actors/episodes"] = float(len(stats))
        values["actors/param_lag"] = lag
        for goal, name in enumerate(self.goals.names):
            chosen = sum(s.get(f"chosen_{goal}", 0.0) for s in stats)
            reached = sum(s.get(f"reached_{goal}", 0.0) for s in stats)
            values[f"goals/chosen/{name}"] = chosen
            if chosen:
                values[f"goals/success/{name}"] = reached / chosen
        self.metrics.scalars(self.env_steps, values)
        self.metrics.flush()  # `hdqn plot` of a run in progress sees the last second

    # --- the loop ------------------------------------------------------------------------
    def run(self, max_updates: int | None) -> None:
        lc = self.config.learner
        self.broadcast()
        self.log.info("broadcast parameters v%d; waiting for experience", self.version)
        last_poll = last_checkpoint = last_log = last_rate = time.monotonic()
        rate_updates = since_broadcast = 0
        started_learning = False
        while not self.stop.is_set():
            now = time.monotonic()
            if now - last_poll >= STATUS_POLL_S:
                self.poll_replay()
                self._log_episodes()
                last_poll = now
            if max_updates is not None and self.controller.updates >= max_updates:
                break
            allowed = lc.updates_per_env_step * self.env_steps
            did = 0
            for learner, fetcher, tag in ((self.controller, self.fetchers["d1"], "controller"),
                                          (self.meta, self.fetchers["d2"], "meta")):
                if learner.updates >= allowed:
                    continue
                batch = fetcher.take()
                if batch is None:
                    continue
                try:
                    figures = learner.update(batch)
                except FloatingPointError as error:
                    self.skipped_batches += 1
                    self.log.warning("skipped a %s batch: %s", tag, error)
                    continue
                did += 1
                if self.prioritized and "indices" in batch:
                    self._send_priorities(tag, batch["indices"], figures["td_errors"])
                if learner.updates % 10 == 0:
                    self.metrics.scalars(learner.updates, {
                        f"{tag}/loss": figures["loss"], f"{tag}/mean_q": figures["mean_q"],
                        f"{tag}/grad_norm": figures["grad_norm"]})
            if did and not started_learning:
                started_learning = True
                self.log.info("learning started at %d env steps", self.env_steps)
            rate_updates += did
            since_broadcast += did
            if since_broadcast >= lc.broadcast_every:
                self.broadcast()
                since_broadcast = 0
            if now - last_rate >= 5.0:
                self.updates_per_s = rate_updates / (now - last_rate)
                self._write_progress()
                rate_updates, last_rate = 0, now
            if lc.checkpoint_every_s > 0 and now - last_checkpoint >= lc.checkpoint_every_s:
                self.checkpoint()
                self.metrics.flush()
                last_checkpoint = now
            if now - last_log >= LOG_EVERY_S:
                self.log.info("%d/%d updates, v%d, %d env steps, %.1f updates/s",
                              self.controller.updates, self.meta.updates, self.version,
                              self.env_steps, self.updates_per_s)
                last_log = now
            if not did:
                self.stop.wait(0.005)

    def _write_progress(self) -> None:
        self.metrics.scalars(self.controller.updates, {
            "learner/updates_per_s": self.updates_per_s,
            "learner/param_version": float(self.version),
            "learner/epsilon2": self.epsilon2, "learner/env_steps": float(self.env_steps)})

    def close(self) -> None:
        self.stop.set()
        self.checkpoint()
        self._log_episodes()
        self._write_progress()
        self.metrics.close()
        for fetcher in self.fetchers.values():
            for thread in fetcher.threads:
                thread.join(timeout=12.0)


def run(args: argparse.Namespace) -> int:
    if args.device:
        args.overrides = [*args.overrides, f"learner.device={args.device}"]
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    log = process_logger(ROLE, args.id)
    torch.set_num_threads(config.learner.torch_threads)
    try:
        device = pick_device(config.learner.device)
    except ValueError as error:
        log.error("%s", error)
        return 2
    keys = Keys(config.run.name)
    with stop_on_signals() as stop, open_session(settings) as session:
        rivals = [ident for _, ident in alive_members(session, keys, ROLE)]
        if rivals:
            log.error("run %s already has a learner (%s); refusing to start a second one "
                      "that would fight it over the parameters", config.run.name,
                      ", ".join(rivals))
            return 3
        token = declare_liveliness(session, keys, ROLE, args.id)
        try:
            learner = Learner(config, args.id, session, keys, stop, device)
        except CheckpointError as error:
            log.error("cannot resume: %s", error)
            return 4
        log.info("learning on %s; goals %s", device, ", ".join(learner.goals.names))
        try:
            learner.run(args.max_updates)
        finally:
            learner.close()
            token.undeclare()
    return 0
