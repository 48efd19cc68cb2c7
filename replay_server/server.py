"""`hdqn replay`: the replay server, D1 and D2 behind Zenoh.

Subscriber callbacks only decode, validate and enqueue; one worker thread inserts, so the
tables see one writer and a segment's steps arrive in the order its actor sent them. The
ingestion queue is bounded in messages and bytes; when it is full the callback waits, which
with RELIABLE + BLOCK publishers slows the senders instead of dropping their data. Sample
queries are answered from the queryable's callback under the table's lock, after the rate
limiter agrees; a request that must wait is answered `not_ready` with the reason. Anything that
fails validation is dropped and counted by key and reason in `status`; the 1st, 10th, 100th...
of each reason is logged, so that a flood of garbage cannot flood the log.

Snapshots go to <run_dir>/replay/snapshot.npz every `replay.snapshot_interval_s` and on
SIGTERM/SIGINT, and are restored on start. The Zenoh session is closed on every exit path.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from hdqn.common import wire
from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config
from hdqn.common.lifecycle import stop_on_signals
from hdqn.common.logs import process_logger
from hdqn.common.zenoh_util import (
    Keys,
    ZenohSetupError,
    add_zenoh_arguments,
    check_key_chunk,
    declare_liveliness,
    open_session,
    zenoh_settings,
)
from hdqn.replay_server.storage import (
    D1Table,
    D2Table,
    RateLimiter,
    load_snapshot,
    save_snapshot,
)

ROLE = "replay"
SNAPSHOT_NAME = "snapshot.npz"
_TICK_S = 0.5
_RATE_WINDOW_S = 10.0
_DRAIN_S = 0.5  # on stop, between leaving the run and closing the data subscribers


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser)
    parser.add_argument("--id", default="0", help="this server's id in status and liveliness keys")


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
class _Table:
    """One table with what guards it: its lock, its rate limiter and its random stream."""

    name: str
    store: D1Table | D2Table
    limiter: RateLimiter
    rng: np.random.Generator
    lock: threading.Lock
    inserted: int = 0  # items inserted by this process
    sampled: int = 0  # items sampled by this process


class _Rates:
    """Items per second over the last few seconds, from totals sampled on each tick."""

    def __init__(self) -> None:
        self._history: collections.deque[tuple[float, dict[str, int]]] = collections.deque()

    def tick(self, now: float, totals: dict[str, int]) -> None:
        self._history.append((now, totals))
        while len(self._history) > 2 and now - self._history[1][0] >= _RATE_WINDOW_S:
            self._history.popleft()

    def per_second(self, name: str) -> float:
        if len(self._history) < 2:
            return 0.0
        (t0, first), (t1, last) = self._history[0], self._history[-1]
        return (last[name] - first[name]) / max(t1 - t0, 1e-9)


class ReplayServer:
    """D1 and D2 with their limiters, fed and sampled over one Zenoh session."""

    def __init__(self, config: Config, session: zenoh.Session, ident: str,
                 stop: threading.Event) -> None:
        self.config = config
        self.session = session
        self.ident = check_key_chunk(ident, "--id")
        self.stop = stop
        self.keys = Keys(config.run.name)
        self.limits = wire.WireLimits.from_config(config)
        self.sender = wire.Sender(config.run.name, ROLE, ident)
        self.log = process_logger(ROLE, ident)
        self.snapshot_path = snapshot_path(config)
        replay = config.replay
        self.queue = IngestQueue(replay.ingest_queue, replay.ingest_queue_mib * 2**20)
        self.tables = self._restore_or_create()
        self.started = time.monotonic()
        self._counts_lock = threading.Lock()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.actor_steps: collections.OrderedDict[str, int] = collections.OrderedDict()
        self.alive: dict[tuple[str, str], float] = {}
        self.rates = _Rates()
        self.snapshots = 0
        self.last_snapshot_s = 0.0
        self.last_snapshot_at = time.monotonic()
        self._worker = threading.Thread(target=self._insert_loop, name="replay-insert",
                                        daemon=True)
        self._intake_closed = threading.Event()
        self._worker_done = threading.Event()
        self._declared: list[Any] = []

    # -- tables and snapshots -------------------------------------------------------------

    def _restore_or_create(self) -> dict[str, _Table]:
        replay = self.config.replay
        stores: dict[str, D1Table | D2Table]
        counts: dict[str, dict[str, int]] = {}
        try:
            stores, extra = load_snapshot(self.snapshot_path)
            counts = extra.get("limiters", {})
            self.log.info("restored %s: d1 %d transitions, d2 %d", self.snapshot_path,
                          len(stores["d1"]), len(stores["d2"]))
            for name, capacity in (("d1", replay.d1_capacity), ("d2", replay.d2_capacity)):
                if stores[name].capacity != capacity:
                    self.log.warning("%s keeps the snapshot's capacity %d, not the configured "
                                     "%d", name, stores[name].capacity, capacity)
        except FileNotFoundError:
            stores = {
                "d1": D1Table(replay.d1_capacity, sampler=replay.sampler,
                              alpha=replay.priority_alpha, beta=replay.priority_beta),
                "d2": D2Table(replay.d2_capacity, sampler=replay.sampler,
                              alpha=replay.priority_alpha, beta=replay.priority_beta),
            }
        seed = np.random.SeedSequence(self.config.run.seed).spawn(2)
        tables = {}
        for (name, store), table_seed in zip(stores.items(), seed, strict=True):
            saved = counts.get(name, {})
            limiter = RateLimiter(getattr(replay, f"{name}_min_size"), replay.samples_per_insert,
                                  replay.error_buffer, name=name,
                                  inserts=int(saved.get("inserts", len(store))),
                                  samples=int(saved.get("samples", 0)))
            tables[name] = _Table(name, store, limiter, np.random.default_rng(table_seed),
                                  threading.Lock())
        return tables

    @contextlib.contextmanager
    def _all_locked(self) -> Iterator[None]:
        with self.tables["d1"].lock, self.tables["d2"].lock:
            yield

    def snapshot(self) -> None:
        """Write both tables atomically; inserts and samples wait while it is written."""
        self.snapshot_path.parent.mkdir(parents=True, exist_ok=True)
        started = time.monotonic()
        with self._all_locked():
            extra = {"limiters": {name: {"inserts": t.limiter.inserts,
                                         "samples": t.limiter.samples}
                                  for name, t in self.tables.items()}}
            save_snapshot(self.snapshot_path, {n: t.store for n, t in self.tables.items()},
                          extra)
            sizes = {name: len(t.store) for name, t in self.tables.items()}
        self.snapshots += 1
        self.last_snapshot_at = time.monotonic()
        self.last_snapshot_s = self.last_snapshot_at - started
        self.log.info("snapshot %s: d1 %d, d2 %d in %.2f s", self.snapshot_path, sizes["d1"],
                      sizes["d2"], self.last_snapshot_s)

    # -- rejections -----------------------------------------------------------------------

    def _reject(self, key: str, reason: str, detail: str, source: str) -> None:
        """Count a dropped message; log the 1st, 10th, 100th... of each kind, so that a flood
        of garbage cannot flood the log."""
        name = f"{key}.{reason}"
        with self._counts_lock:
            self.rejected[name] += 1
            count = self.rejected[name]
        if count == 10 ** (len(str(count)) - 1):
            self.log.warning("rejected a %s message from %s (%s: %d so far): %s", key, source,
                             name, count, detail[:200])

    def _accept(self, payload: zenoh.ZBytes | None,
                decoder: Callable[[bytes, wire.WireLimits], Any]) -> Any:
        """The decoded message, or WireError; an oversized payload is refused before any copy."""
        size = len(payload) if payload is not None else 0
        if size > self.limits.max_payload:
            raise wire.WireError("too_large", f"{size} bytes exceeds the limit of "
                                              f"{self.limits.max_payload}")
        message = decoder(payload.to_bytes() if payload is not None else b"", self.limits)
        if message.sender.run != self.keys.run:
            raise wire.WireError("wrong_run", f"sent for run {message.sender.run!r}")
        return message

    # -- ingestion ------------------------------------------------------------------------

    def _ingest(self, key: str, decoder: Callable[[bytes, wire.WireLimits], Any]
                ) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                message = self._accept(sample.payload, decoder)
            except wire.WireError as error:
                self._reject(key, error.reason, error.detail, str(sample.key_expr))
                return
            while not self.queue.put(message, len(sample.payload), timeout=_TICK_S):
                if self._worker_done.is_set():
                    self._reject(key, "shutdown", "the server is stopping",
                                 str(sample.key_expr))
                    return

        return on_sample

    def _insert_loop(self) -> None:
        try:
            while True:
                message = self.queue.get(timeout=_TICK_S)
                if message is None:
                    if self._intake_closed.is_set():
                        return
                    continue
                self._insert(message)
        finally:
            self._worker_done.set()

    def _insert(self, message: wire.D1Segment | wire.D2Transitions | wire.PriorityUpdate) -> None:
        if isinstance(message, wire.PriorityUpdate):
            table = self.tables[message.table]
            try:
                with table.lock:
                    table.store.update_priorities(message.indices, message.priorities)
            except ValueError as error:
                self._reject("priorities", "inconsistent", str(error), message.sender.id)
            return
        if isinstance(message, wire.D1Segment):
            table = self.tables["d1"]
            try:
                with table.lock:
                    added = table.store.add_segment(
                        message.actor, message.episode, message.first_step, message.frames,
                        message.action, message.goal, message.intrinsic, message.extrinsic,
                        message.goal_reached, message.terminal, message.episode_end)
            except ValueError as error:
                self._reject("d1", "inconsistent", str(error), message.actor)
                return
            with self._counts_lock:
                self.actor_steps[message.actor] = self.actor_steps.pop(message.actor, 0) + added
                while len(self.actor_steps) > self.config.replay.max_actors:
                    self.actor_steps.popitem(last=False)
        else:
            table = self.tables["d2"]
            try:
                with table.lock:
                    added = table.store.add(message.s0, message.goal, message.F, message.sN,
                                            message.terminal, message.steps)
            except ValueError as error:
                self._reject("d2", "inconsistent", str(error), message.sender.id)
                return
        table.limiter.on_insert(added)
        table.inserted += added

    # -- queries --------------------------------------------------------------------------

    def _on_sample_query(self, query: zenoh.Query) -> None:
        with query:
            try:
                request = self._accept(query.payload, wire.decode_sample_request)
                reply = wire.encode(self._sample(request), self.limits)
            except wire.WireError as error:
                self._reject("sample", error.reason, error.detail, "a sample query")
                query.reply_err(f"{error.reason}: {error.detail}")
                return
            query.reply(self.keys.sample, reply)

    def _sample(self, request: wire.SampleRequest) -> wire.SampleReply | wire.NotReady:
        if wire.batch_nbytes(request.table, request.batch_size) > self.limits.max_payload - 4096:
            raise wire.WireError("too_large", f"a {request.table} batch of "
                                 f"{request.batch_size} exceeds the message size limit")
        table = self.tables[request.table]
        with table.lock:
            reason = table.limiter.check(len(table.store), request.batch_size)
            if reason is None:
                batch = table.store.sample(request.batch_size, table.rng)
                table.limiter.on_sample(request.batch_size)
                table.sampled += request.batch_size
        if reason is not None:
            return wire.NotReady(self.sender, request.table, request.request_id,
                                 reason[:self.limits.max_text])
        return wire.SampleReply(self.sender, request.table, request.request_id, batch)

    def _on_status_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.status(ROLE, self.ident),
                        wire.encode(wire.Status(self.sender, self.status()), self.limits))

    def status(self) -> dict[str, Any]:
        """Sizes, rates, rejections, the ingestion queue and the attached actors."""
        counters: dict[str, Any] = {"uptime_s": round(time.monotonic() - self.started, 3)}
        for name, table in self.tables.items():
            with table.lock:
                size, nbytes = len(table.store), table.store.nbytes
            ready = table.limiter.check(size, self.config.learner.batch_size)
            counters[name] = {
                "size": size, "capacity": table.store.capacity, "nbytes": nbytes,
                "sampler": table.store.sampler, "inserted": table.inserted,
                "sampled": table.sampled, "inserts_per_s": round(self.rates.per_second(
                    f"{name}.inserted"), 1),
                "samples_per_s": round(self.rates.per_second(f"{name}.sampled"), 1),
                "limiter_inserts": table.limiter.inserts,
                "limiter_samples": table.limiter.samples,
                "not_ready": (ready or "")[:self.limits.max_text],
            }
        with self._counts_lock:
            counters["rejected"] = dict(self.rejected)
            counters["rejected_total"] = sum(self.rejected.values())
            alive_actors = [ident for role, ident in self.alive if role == "actor"]
            counters["actors"] = {ident: self.actor_steps.get(ident, 0)
                                  for ident in alive_actors[:self.limits.max_entries]}
            counters["alive"] = dict(collections.Counter(role for role, _ in self.alive))
            counters["ingest"] = {"queued": len(self.queue), "queued_bytes": self.queue.nbytes,
                                  "max_items": self.queue.max_items,
                                  "max_bytes": self.queue.max_bytes,
                                  "waits": self.queue.waits,
                                  "wait_s": round(self.queue.wait_s, 3)}
        counters["snapshot"] = {"path": str(self.snapshot_path)[-self.limits.max_text:],
                                "count": self.snapshots,
                                "seconds": round(self.last_snapshot_s, 3),
                                "age_s": round(time.monotonic() - self.last_snapshot_at, 1)}
        return counters

    # -- liveliness -----------------------------------------------------------------------

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        who = self.keys.parse_alive(str(sample.key_expr))
        if who is None or who == (ROLE, self.ident):
            return
        role, ident = who
        with self._counts_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if len(self.alive) < self.config.replay.max_actors * 2:
                    self.alive[who] = time.monotonic()
                joined = True
            else:
                self.alive.pop(who, None)
                joined = False
        self.log.info("%s %s/%s", "joined:" if joined else "left:", role, ident)

    # -- the process ----------------------------------------------------------------------

    def serve(self) -> None:
        """Declare everything, then tick (rates, periodic snapshots) until asked to stop."""
        keys, session = self.keys, self.session
        self._worker.start()
        self._declared = [
            session.declare_subscriber(keys.d1_all, self._ingest("d1", wire.decode_d1_segment)),
            session.declare_subscriber(keys.d2_all,
                                       self._ingest("d2", wire.decode_d2_transitions)),
            session.declare_subscriber(keys.priorities_all,
                                       self._ingest("priorities", wire.decode_priority_update)),
            session.declare_queryable(keys.sample, self._on_sample_query),
            session.declare_queryable(keys.status(ROLE, self.ident), self._on_status_query),
            session.liveliness().declare_subscriber(keys.alive_all, self._on_liveliness,
                                                    history=True),
            declare_liveliness(session, keys, ROLE, self.ident),
        ]
        self.log.info("serving run %r: d1 %d/%d, d2 %d/%d, sampler %s", keys.run,
                      len(self.tables["d1"].store), self.tables["d1"].store.capacity,
                      len(self.tables["d2"].store), self.tables["d2"].store.capacity,
                      self.config.replay.sampler)
        interval = self.config.replay.snapshot_interval_s
        self.rates.tick(time.monotonic(), self._totals())
        while not self.stop.is_set():
            self.stop.wait(_TICK_S)
            now = time.monotonic()
            self.rates.tick(now, self._totals())
            if interval and now - self.last_snapshot_at >= interval and not self.stop.is_set():
                self.snapshot()

    def _totals(self) -> dict[str, int]:
        return {f"{name}.{what}": getattr(table, what) for name, table in self.tables.items()
                for what in ("inserted", "sampled")}

    def shutdown(self) -> None:
        """Stop taking data, insert what is queued, then write the final snapshot."""
        self.stop.set()
        if self._declared:
            # The liveliness token (declared last) goes first: actors start holding their data,
            # and what they sent before they saw it go still finds the subscribers declared.
            self._declared.pop().undeclare()
            time.sleep(_DRAIN_S)
        for declared in self._declared:
            declared.undeclare()
        self._declared = []
        self._intake_closed.set()
        if self._worker.is_alive():
            self._worker.join()
        self.snapshot()


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    check_key_chunk(args.id, "--id")
    log = process_logger(ROLE, args.id)
    with stop_on_signals() as stop:
        try:
            with open_session(settings) as session:
                server = ReplayServer(config, session, args.id, stop)
                try:
                    if not stop.is_set():
                        server.serve()
                finally:
                    server.shutdown()
            log.info("stopped")
            return 0
        except ZenohSetupError as error:
            log.error("%s", error)
            return 1
        except (ValueError, OSError) as error:  # a snapshot that cannot be read or written
            log.error("%s", error)
            return 1

