"""The replay server's core: D1 and D2 behind their locks and rate limiters, without Zenoh.

`insert` takes the records the codec decoded (D1 segments, D2 transitions, priority updates)
and `sample` answers a request with a batch or a `NotReady` naming the reason, the rate
limiter having the last word. Every answer carries the server's `ReplayProgress`: how many env
steps this incarnation has put into D1, from which the learner counts experience. Rejections
are counted by key and reason; the 1st, 10th, 100th... of each is logged, so that a flood of
garbage cannot flood the log. `status()` is what `hdqn status` shows. The Zenoh shell
(`server.py`) feeds it from subscribers and a queryable.
"""

from __future__ import annotations

import collections
import contextlib
import random
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hdqn.common.config import Config
from hdqn.common.runtime import worth_logging
from hdqn.common.transport import codec
from hdqn.common.transport.messages import (
    HOLD_INSERTS,
    D1Segment,
    D2Transitions,
    NotReady,
    PriorityUpdate,
    ReplayProgress,
    SampleReply,
    SampleRequest,
    Sender,
    Shapes,
    SharedSampleReply,
)
from hdqn.common.transport.shared_tables import host_identity
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from hdqn.replay_server.rate_limiter import RateLimiter, configured_ratio, limiter_for
from hdqn.replay_server.shared import share_tables, shared_margin
from hdqn.replay_server.snapshot import load_newest_sound, save_snapshot

SNAPSHOT_NAME = "snapshot.npz"
RATE_WINDOW_S = 10.0
PACE_WINDOW_S = 60.0  # the recent samples per env step


def snapshot_path(config: Config) -> Path:
    """Where the server of this config keeps its snapshot."""
    return config.run.directory() / "replay" / SNAPSHOT_NAME


class IngestQueue:
    """A FIFO bounded both in items and in bytes; `put` waits for room up to a timeout.

    One item larger than the byte bound is still admitted when the queue is empty, so that a
    message the codec accepted can always get through.
    """

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.waits = 0  # puts that found the queue full
        self.wait_s = 0.0  # time they spent waiting
        self._items: collections.deque[tuple[Any, int]] = collections.deque()
        self._bytes = 0
        self._changed = threading.Condition()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def put(self, item: Any, nbytes: int, timeout: float) -> bool:
        """Enqueue unless still full after `timeout` seconds; says whether it was enqueued."""
        def has_room() -> bool:
            return not self._items or (len(self._items) < self.max_items
                                       and self._bytes + nbytes <= self.max_bytes)

        with self._changed:
            if not has_room():
                self.waits += 1
                started = time.monotonic()
                room = self._changed.wait_for(has_room, timeout)
                self.wait_s += time.monotonic() - started
                if not room:
                    return False
            self._items.append((item, nbytes))
            self._bytes += nbytes
            self._changed.notify_all()
            return True

    def get(self, timeout: float) -> Any | None:
        """The oldest item, or None after `timeout` seconds of an empty queue."""
        with self._changed:
            if not self._changed.wait_for(lambda: bool(self._items), timeout):
                return None
            item, nbytes = self._items.popleft()
            self._bytes -= nbytes
            self._changed.notify_all()
            return item


@dataclass
class GuardedTable:
    """One table with what guards it: its lock, its rate limiter and its random stream."""

    name: str
    storage: D1Table | D2Table
    limiter: RateLimiter
    rng: np.random.Generator
    lock: threading.Lock
    inserted: int = 0  # items inserted by this process
    env_steps: int = 0  # the env steps they hold (a D2 item: its option's)
    sampled: int = 0  # items sampled by this process
    priorities_updated: int = 0  # items whose priority a learner sent
    shared_answers: int = 0  # batches answered with where their frames lie, not the frames


class _Rates:
    """Items per second over the last `window_s` seconds, from totals sampled on each tick."""

    def __init__(self, window_s: float = RATE_WINDOW_S) -> None:
        self.window_s = window_s
        self._history: collections.deque[tuple[float, dict[str, int]]] = collections.deque()

    def tick(self, now: float, totals: dict[str, int]) -> None:
        self._history.append((now, totals))
        while len(self._history) > 2 and now - self._history[1][0] >= self.window_s:
            self._history.popleft()

    def per_second(self, name: str) -> float:
        if len(self._history) < 2:
            return 0.0
        (t0, first), (t1, last) = self._history[0], self._history[-1]
        return (last[name] - first[name]) / max(t1 - t0, 1e-9)


class ReplayService:
    """D1 and D2 of one run, their limiters, rejection counts and snapshots."""

    def __init__(self, config: Config, shapes: Shapes, sender: Sender, log: Any,
                 snapshot_file: Path | None = None) -> None:
        self.config, self.shapes, self.sender, self.log = config, shapes, sender, log
        self.limits = codec.WireLimits.of_run(shapes, config.zenoh.max_message_mib)
        self.snapshot_path = snapshot_file or snapshot_path(config)
        self.incarnation = random.SystemRandom().getrandbits(63)
        self.env_steps = 0  # controller steps this incarnation inserted into D1
        # D1 steps stored per actor, carried over restarts by the snapshot (bounded)
        self.actor_steps: collections.OrderedDict[str, int] = collections.OrderedDict()
        self.tables = self._restore_or_create()
        # Frames in files a learner on this host maps: it is answered where they lie.
        self.host = host_identity()
        self.shared_files = share_tables(config, shapes, sender.id, self.incarnation,
                                         {n: t.storage for n, t in self.tables.items()}, log)
        self.started = time.monotonic()
        self._counts_lock = threading.Lock()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.alive: dict[tuple[str, str], float] = {}
        self.rates = _Rates()
        self.pace_rates = _Rates(PACE_WINDOW_S)  # D2's env steps come an option at a time
        self.snapshots = 0
        self.snapshot_sizes = {"d1": 0, "d2": 0}  # what the last snapshot written holds
        self.last_snapshot_s = 0.0
        self.last_snapshot_at = time.monotonic()

    # -- tables and snapshots -------------------------------------------------------------

    def _new_stores(self) -> dict[str, D1Table | D2Table]:
        replay, shapes = self.config.replay, self.shapes
        sampling = {"sampler": replay.sampler, "alpha": replay.priority_alpha,
                    "beta": replay.priority_beta}
        return {"d1": D1Table(replay.d1_capacity, shapes.frame, shapes.stack, **sampling),
                "d2": D2Table(replay.d2_capacity, shapes.state, shapes.n_goals, **sampling)}

    def _restore_or_create(self) -> dict[str, GuardedTable]:
        replay = self.config.replay
        counts: dict[str, dict[str, Any]] = {}
        self.restored = {"d1": 0, "d2": 0}  # what this incarnation started from
        self.restored_from = ""  # the snapshot file's name ("": started with empty tables)
        self.fallbacks = 0  # snapshot files passed over as missing or damaged
        try:
            used, stores, extra, passed = load_newest_sound(self.snapshot_path)
            if passed:  # one line: which file was passed over, why, and what is used instead
                self.log.warning("passed over %s; restoring from %s instead",
                                 "; ".join(why for _, why in passed), used)
            self.restored_from, self.fallbacks = used.name, len(passed)
            self.restored = {name: len(store) for name, store in stores.items()}
            counts = extra.get("limiters", {})
            saved = extra.get("actor_steps", {})
            if isinstance(saved, dict):
                self.actor_steps.update(list(
                    (str(k), v) for k, v in saved.items() if isinstance(v, int) and v >= 0
                )[-replay.max_actors:])
            self.log.info("restored %s: d1 %d transitions, d2 %d", used,
                          len(stores["d1"]), len(stores["d2"]))
            for name, capacity in (("d1", replay.d1_capacity), ("d2", replay.d2_capacity)):
                if stores[name].capacity != capacity:
                    self.log.warning("%s keeps the snapshot's capacity %d, not the configured "
                                     "%d", name, stores[name].capacity, capacity)
        except FileNotFoundError:
            stores = self._new_stores()
        # The windows D1 samples are the run's, whatever the snapshot's run had.
        stores["d1"].set_window(self.config.learner.n_step, self.config.learner.meta_gamma)
        tables = {}
        seeds = np.random.SeedSequence(self.config.run.seed).spawn(2)
        for (name, store), seed in zip(stores.items(), seeds, strict=True):
            tables[name] = GuardedTable(name, store,
                                        limiter_for(self.config, name, counts.get(name)),
                                        np.random.default_rng(seed), threading.Lock())
        return tables

    def holds_inserts(self) -> bool:
        """Whether actors should hold their data: a table's experience runs ahead of its
        samples (`replay.pacing = cadence`)."""
        return any(table.limiter.inserts_ahead() for table in self.tables.values())

    @contextlib.contextmanager
    def _all_locked(self) -> Iterator[None]:
        with self.tables["d1"].lock, self.tables["d2"].lock:
            yield

    def snapshot(self) -> None:
        """Write both tables atomically; inserts and samples wait while it is written."""
        started = time.monotonic()
        with self._all_locked():
            with self._counts_lock:
                actor_steps = dict(self.actor_steps)
            extra = {"limiters": {name: t.limiter.state() for name, t in self.tables.items()},
                     "actor_steps": actor_steps}
            save_snapshot(self.snapshot_path, {n: t.storage for n, t in self.tables.items()},
                          extra)
            sizes = {name: len(t.storage) for name, t in self.tables.items()}
        self.snapshots += 1
        self.snapshot_sizes = sizes
        self.last_snapshot_at = time.monotonic()
        self.last_snapshot_s = self.last_snapshot_at - started
        self.log.info("snapshot %s: d1 %d, d2 %d in %.2f s", self.snapshot_path, sizes["d1"],
                      sizes["d2"], self.last_snapshot_s)

    # -- rejections -----------------------------------------------------------------------

    def reject(self, key: str, reason: str, detail: str, source: str) -> None:
        """Count a dropped message; log the 1st, 10th, 100th... of each kind."""
        name = f"{key}.{reason}"
        with self._counts_lock:
            self.rejected[name] += 1
            count = self.rejected[name]
        if worth_logging(count):
            self.log.warning("rejected a %s message from %s (%s: %d so far): %s", key, source,
                             name, count, detail[:200])

    def check_run(self, sender: Sender) -> None:
        if sender.run != self.sender.run:
            raise codec.WireError("wrong_run", f"sent for run {sender.run!r}")

    # -- data -----------------------------------------------------------------------------

    def insert(self, message: D1Segment | D2Transitions | PriorityUpdate) -> None:
        """Store a decoded record; one that breaks a table's invariants is rejected."""
        if isinstance(message, PriorityUpdate):
            table = self.tables[message.table]
            try:
                with table.lock:
                    table.storage.update_priorities(message.indices, message.priorities)
                    table.priorities_updated += len(message.indices)
            except ValueError as error:
                self.reject("priorities", "inconsistent", str(error), message.sender.id)
            return
        name = "d1" if isinstance(message, D1Segment) else "d2"
        table = self.tables[name]
        try:
            with table.lock:
                added = table.storage.add(message)
        except ValueError as error:
            self.reject(name, "inconsistent", str(error), message.sender.id)
            return
        if name == "d1":
            experience = added
            with self._counts_lock:
                self.env_steps += added
                actor = message.sender.id
                self.actor_steps[actor] = self.actor_steps.pop(actor, 0) + added
                while len(self.actor_steps) > self.config.replay.max_actors:
                    self.actor_steps.popitem(last=False)
        else:
            experience = int(message.steps.sum())
        table.limiter.on_insert(experience)
        table.inserted += added
        table.env_steps += experience

    @property
    def progress(self) -> ReplayProgress:
        return ReplayProgress(self.incarnation, self.env_steps)

    def release_tables(self) -> None:
        """Remove the shared table files (a learner's mappings stay valid until it drops them)."""
        for shared in self.shared_files.values():
            shared.remove()

    def sample(self, request: SampleRequest) -> SampleReply | SharedSampleReply | NotReady:
        """A batch, or why there is none yet; WireError for a request too big to answer.

        A learner on this host (its request names this host) is answered where the batches'
        frames lie in the shared table files instead of the frames: up to `request.count`
        batches, as many as the rate limiter allows."""
        if codec.batch_nbytes(self.shapes, request.table, request.batch_size,
                              self.config.learner.n_step) \
                > self.limits.max_payload - 4096:
            raise codec.WireError("too_large", f"a {request.table} batch of "
                                  f"{request.batch_size} exceeds the message size limit")
        table = self.tables[request.table]
        same_host = request.host != "" and request.host == self.host
        shared = self.shared_files.get(request.table) if same_host else None
        with table.lock:
            reason = table.limiter.try_sample(len(table.storage), request.batch_size)
            if reason is None:
                if shared is None:
                    batch = table.storage.sample(request.batch_size, table.rng)
                    table.sampled += request.batch_size
                else:  # as many more batches as the learner asked for and the limiter allows
                    count = 1
                    while count < request.count and table.limiter.try_sample(
                            len(table.storage), request.batch_size) is None:
                        count += 1
                    writes = 1.0 if request.table == "d1" else \
                        min(1.0, table.inserted / max(table.env_steps, 1))
                    margin = shared_margin(self.config, request.table, table.storage.capacity,
                                           writes)
                    refs, items, frame_counts = table.storage.sample_refs(
                        request.batch_size, table.rng, count, margin)
                    table.sampled += count * request.batch_size
                    table.shared_answers += count
        if reason is not None:
            return NotReady(self.sender, request.table, request.request_id, self.progress,
                            reason[:self.limits.max_text])
        if shared is not None:
            return SharedSampleReply(self.sender, request.request_id, self.progress,
                                     request.table, shared.name, shared.token, refs, items,
                                     frame_counts)
        return SampleReply(self.sender, request.request_id, self.progress, batch)

    # -- presence and status ---------------------------------------------------------------

    def member(self, role: str, ident: str, joined: bool) -> None:
        """A process of the run joined or left (bounded: a flood of tokens cannot grow this)."""
        who = (role, ident)
        with self._counts_lock:
            if joined and len(self.alive) < self.config.replay.max_actors * 2:
                self.alive[who] = time.monotonic()
            elif not joined:
                self.alive.pop(who, None)
        self.log.info("%s %s/%s", "joined:" if joined else "left:", role, ident)

    def tick(self) -> None:
        totals = {f"{name}.{what}": getattr(table, what) for name, table in self.tables.items()
                  for what in ("inserted", "env_steps", "sampled")}
        self.rates.tick(time.monotonic(), totals)
        self.pace_rates.tick(time.monotonic(), totals)

    def status(self, ingest: IngestQueue | None = None) -> dict[str, Any]:
        """Sizes, rates, rejections, the attached actors, and the ingestion queue if given."""
        counters: dict[str, Any] = {"uptime_s": round(time.monotonic() - self.started, 3),
                                    "env_steps": self.env_steps,
                                    "pacing": self.config.replay.pacing,
                                    HOLD_INSERTS: self.holds_inserts()}
        for name, table in self.tables.items():
            with table.lock:
                size, nbytes = len(table.storage), table.storage.nbytes
            ready = table.limiter.why_waiting(size, self.config.learner.batch_size)
            limiter = table.limiter.state()
            measured = table.limiter.samples_per_env_step()
            steps_per_s = self.pace_rates.per_second(f"{name}.env_steps")
            counters[name] = {
                "size": size, "capacity": table.storage.capacity, "nbytes": nbytes,
                "sampler": table.storage.sampler, "inserted": table.inserted,
                "sampled": table.sampled, "priorities_updated": table.priorities_updated,
                "inserts_per_s": round(self.rates.per_second(f"{name}.inserted"), 1),
                "samples_per_s": round(self.rates.per_second(f"{name}.sampled"), 1),
                "limiter_env_steps": limiter["inserts"], "limiter_samples": limiter["samples"],
                "configured_samples_per_env_step": configured_ratio(self.config, name),
                "holds_inserts": table.limiter.inserts_ahead(),
                "not_ready": (ready or "")[:self.limits.max_text],
                "shared_file": (self.shared_files[name].name if name in self.shared_files
                                else "")[:self.limits.max_text],
                "shared_answers": table.shared_answers,
            }
            # The cadence, once the table was first asked for a batch: samples per env step
            # inserted since, over the whole run and over the last minute.
            if limiter["ready_at"] is not None:
                counters[name]["limiter_ready_at"] = limiter["ready_at"]
            if measured is not None:
                counters[name]["samples_per_env_step"] = round(measured, 3)
            if steps_per_s > 0:
                counters[name]["samples_per_env_step_recent"] = round(
                    self.pace_rates.per_second(f"{name}.sampled") / steps_per_s, 3)
        with self._counts_lock:
            counters["rejected"] = dict(self.rejected)
            counters["rejected_total"] = sum(self.rejected.values())
            alive_actors = [ident for role, ident in self.alive if role == "actor"]
            counters["actors"] = {ident: self.actor_steps.get(ident, 0)
                                  for ident in alive_actors[:self.limits.max_entries]}
            counters["alive"] = dict(collections.Counter(role for role, _ in self.alive))
        if ingest is not None:
            counters["ingest"] = {"queued": len(ingest), "queued_bytes": ingest.nbytes,
                                  "max_items": ingest.max_items, "max_bytes": ingest.max_bytes,
                                  "waits": ingest.waits, "wait_s": round(ingest.wait_s, 3)}
        counters["restored"] = dict(self.restored)
        counters["restored_from"] = self.restored_from
        counters["fallbacks"] = self.fallbacks
        counters["snapshot"] = {"path": str(self.snapshot_path)[-self.limits.max_text:],
                                "count": self.snapshots, **self.snapshot_sizes,
                                "seconds": round(self.last_snapshot_s, 3),
                                "age_s": round(time.monotonic() - self.last_snapshot_at, 1)}
        return counters
