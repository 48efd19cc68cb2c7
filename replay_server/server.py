"""`hdqn replay`: the replay server's Zenoh shell around `ReplayService`.

Subscriber callbacks only decode, check and enqueue; one worker thread inserts, so the tables
see one writer and a segment's steps arrive in the order its actor sent them. The ingestion
queue is bounded in messages and bytes; when it is full the callback waits, which with
RELIABLE + BLOCK publishers slows the senders instead of dropping their data. Sample queries
are taken from a bounded channel by `replay.reply_workers` threads, so sampling, encoding and
replying overlap; the rate limiter stays exact under each table's lock. A learner on this
host is answered indices into the table files it maps (`shared.py`); full replies go in
Zenoh's shared memory where `zenoh.shared_memory` is on (`replay.shm_pool_mib`), and Zenoh
sends them over the network to a learner elsewhere. The table files are removed on every exit
path but kill -9. Snapshots go to <run_dir>/replay/snapshot.npz every
`replay.snapshot_interval_s` and on SIGTERM/SIGINT, and are restored on start. The Zenoh
session is closed on every exit path.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.config import Config, ConfigError
from hdqn.common.domains import make_domain
from hdqn.common.failures import CheckpointUnusable
from hdqn.common.runtime import process_logger, stop_on_signals
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys, check_key_chunk
from hdqn.common.transport.messages import (
    D1Segment,
    D2Transitions,
    PriorityUpdate,
    SampleRequest,
    Sender,
)
from hdqn.common.transport.session import (
    AliveWatcher,
    SharedMemoryPayloads,
    StatusResponder,
    add_zenoh_arguments,
    declare_liveliness,
    open_session,
    zenoh_settings,
)
from hdqn.replay_server.service import IngestQueue, ReplayService

ROLE = "replay"
_TICK_S = 0.5
_DRAIN_S = 0.5  # on stop, between leaving the run and closing the data subscribers
_QUERY_CHANNEL = 64  # sample queries waiting for a worker, at most


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, ROLE)
    parser.add_argument("--id", default="0", help="this server's id in status and liveliness keys")


class ReplayServer:
    """D1 and D2 of one run, fed and sampled over one Zenoh session."""

    def __init__(self, config: Config, session: zenoh.Session, ident: str,
                 stop: threading.Event) -> None:
        self.config, self.session, self.stop = config, session, stop
        self.ident = check_key_chunk(ident, "--id")
        self.keys = Keys(config.run.name)
        self.log = process_logger(ROLE, ident)
        self.service = ReplayService(config, make_domain(config).shapes,
                                     Sender(config.run.name, ROLE, ident), self.log)
        replay = config.replay
        self.queue = IngestQueue(replay.ingest_queue, replay.ingest_queue_mib * 2**20)
        self._worker = threading.Thread(target=self._insert_loop, name="replay-insert",
                                        daemon=True)
        self._repliers: list[threading.Thread] = []
        self._intake_closed = threading.Event()
        self._worker_done = threading.Event()
        self._declared: list[Any] = []
        self.replies = SharedMemoryPayloads(
            config.replay.shm_pool_mib if config.zenoh.shared_memory else 0, self.log)

    # -- ingestion ------------------------------------------------------------------------

    def _accept(self, payload: zenoh.ZBytes | None, kind: type) -> Any:
        """The decoded message, or WireError; an oversized payload is refused before any copy."""
        limits = self.service.limits
        size = len(payload) if payload is not None else 0
        if size > limits.max_payload:
            raise codec.WireError("too_large", f"{size} bytes exceeds the limit of "
                                               f"{limits.max_payload}")
        message = codec.decode(payload.to_bytes() if payload is not None else b"", limits, kind)
        self.service.check_run(message.sender)
        return message

    def _ingest(self, key: str, kind: type) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                message = self._accept(sample.payload, kind)
            except codec.WireError as error:
                self.service.reject(key, error.reason, error.detail, str(sample.key_expr))
                return
            while not self.queue.put(message, len(sample.payload), timeout=_TICK_S):
                if self._worker_done.is_set():
                    self.service.reject(key, "shutdown", "the server is stopping",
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
                self.service.insert(message)
        finally:
            self._worker_done.set()

    # -- sampling -------------------------------------------------------------------------

    def _answer(self, query: zenoh.Query) -> None:
        with query:
            try:
                request = self._accept(query.payload, SampleRequest)
                reply = codec.encode(self.service.sample(request), self.service.limits)
            except codec.WireError as error:
                self.service.reject("sample", error.reason, error.detail, "a sample query")
                query.reply_err(f"{error.reason}: {error.detail}")
                return
            query.reply(self.keys.sample, self.replies.wrap(reply))

    def _reply_loop(self, channel: Any) -> None:
        while True:
            try:
                query = channel.recv()
            except zenoh.ZError:  # the channel is closed: the queryable is gone
                return
            try:
                self._answer(query)
            except Exception as error:  # one failed reply must not end the worker
                self.log.warning("sample reply failed: %s", error)

    # -- the process ----------------------------------------------------------------------

    def serve(self) -> None:
        """Declare everything, then tick (rates, periodic snapshots) until asked to stop."""
        keys, session, service = self.keys, self.session, self.service
        self._worker.start()
        queryable = session.declare_queryable(keys.sample,
                                              zenoh.handlers.FifoChannel(_QUERY_CHANNEL))
        self._repliers = [threading.Thread(target=self._reply_loop, args=(queryable.handler,),
                                           name=f"replay-reply-{i}", daemon=True)
                          for i in range(self.config.replay.reply_workers)]
        for thread in self._repliers:
            thread.start()
        self._declared = [
            session.declare_subscriber(keys.d1_all, self._ingest("d1", D1Segment)),
            session.declare_subscriber(keys.d2_all, self._ingest("d2", D2Transitions)),
            session.declare_subscriber(keys.priorities_all,
                                       self._ingest("priorities", PriorityUpdate)),
            queryable,
            StatusResponder(session, keys, service.sender, self.status, self.log),
            AliveWatcher(session, keys, "*", self._on_member),
            declare_liveliness(session, keys, ROLE, self.ident),
        ]
        stores = {name: table.storage for name, table in service.tables.items()}
        self.log.info("serving run %r: d1 %d/%d, d2 %d/%d, sampler %s, %d reply workers",
                      keys.run, len(stores["d1"]), stores["d1"].capacity, len(stores["d2"]),
                      stores["d2"].capacity, self.config.replay.sampler, len(self._repliers))
        interval = self.config.replay.snapshot_interval_s
        service.tick()
        while not self.stop.is_set():
            self.stop.wait(_TICK_S)
            service.tick()
            if interval and time.monotonic() - service.last_snapshot_at >= interval \
                    and not self.stop.is_set():
                service.snapshot()

    def status(self) -> dict[str, Any]:
        counters = self.service.status(self.queue)
        counters["replies"] = {"shared_memory": self.replies.in_shared_memory,
                               "bytes": self.replies.as_bytes}
        return counters

    def _on_member(self, role: str, ident: str, joined: bool, alive: int) -> None:
        if (role, ident) != (ROLE, self.ident):
            self.service.member(role, ident, joined)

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
        for thread in self._repliers:
            thread.join(timeout=5.0)
        self._intake_closed.set()
        if self._worker.is_alive():
            self._worker.join()
        try:
            self.service.snapshot()
        finally:
            self.service.release_tables()


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    check_key_chunk(args.id, "--id")
    log = process_logger(ROLE, args.id)
    with stop_on_signals() as stop, open_session(settings) as session:
        try:
            server = ReplayServer(config, session, args.id, stop)
        except ConfigError:
            raise
        except ValueError as error:  # its snapshot cannot be restored
            raise CheckpointUnusable(
                f"{error}; move it away to start with empty tables, or give this run another "
                f"--run or run.run_dir") from None
        try:
            if not stop.is_set():
                server.serve()
        finally:
            server.shutdown()
    log.info("stopped")
    return 0
