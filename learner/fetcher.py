"""Sample queries kept in flight for one table, so a batch is usually waiting for the network.

A few threads per table each ask the replay server for a minibatch, decode the answer (the
trust boundary: nothing after the codec checks again) and queue the batch, bounded; an answer
that must wait (`not_ready`) is remembered with its reason and retried after a short pause. A
table whose network does not learn now (`wanted`) is not asked: every batch answered counts as
sampled in the replay server's rate limiter.
Every answer's `ReplayProgress` goes to `on_progress`, which is how the learner counts
experience. Without access control anyone may answer on `sample` too: every answer is decoded
on its own and one that does not decode is counted and passed over, so garbage beside the
replay server's answer costs nothing but its decoding.
"""

from __future__ import annotations

import itertools
import queue
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from hdqn.common.runtime import worth_logging
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    Batch,
    NotReady,
    ReplayProgress,
    SampleReply,
    SampleRequest,
    Sender,
)

NOT_READY_BACKOFF_S = 0.2  # before a table first answers a batch: it is filling up
PACED_BACKOFF_S = 0.02  # after: it waits for experience the paced actors are making now
QUERY_TIMEOUT_S = 10.0


class Fetcher:
    """Keeps `in_flight` sample queries of one table outstanding; batches wait, bounded."""

    def __init__(self, session: zenoh.Session, keys: Keys, sender: Sender, table: str,
                 batch_size: int, in_flight: int, limits: codec.WireLimits,
                 stop: threading.Event, log: Any,
                 on_progress: Callable[[str, ReplayProgress], None],
                 wanted: Callable[[], bool] = lambda: True) -> None:
        self.session, self.keys, self.sender, self.table = session, keys, sender, table
        self.batch_size, self.limits, self.stop, self.log = batch_size, limits, stop, log
        self.on_progress, self.wanted = on_progress, wanted
        self.batches: queue.Queue[Batch] = queue.Queue(maxsize=in_flight)
        self.not_ready = ""
        self.failures = 0
        self.received = 0
        self.replies_rejected = 0  # answers that did not decode
        self._ids = itertools.count()
        self.threads = [threading.Thread(target=self._fetch, name=f"fetch-{table}-{i}",
                                         daemon=True) for i in range(in_flight)]
        for thread in self.threads:
            thread.start()

    def _fetch(self) -> None:
        while not self.stop.is_set():
            if not self.wanted():  # a batch taken is a sample counted against the cadence
                self.stop.wait(NOT_READY_BACKOFF_S)
                continue
            request = SampleRequest(self.sender, self.table, self.batch_size, next(self._ids))
            try:
                got = self._answer(self.session.get(
                    self.keys.sample, timeout=QUERY_TIMEOUT_S, payload=codec.encode(request),
                    consolidation=zenoh.ConsolidationMode.NONE))
            except zenoh.ZError as error:
                self.failures += 1
                self.log.warning("sample query on %s failed: %s", self.table, error)
                self.stop.wait(1.0)
                continue
            if got is None:
                self.not_ready = "no reply"
                self.stop.wait(NOT_READY_BACKOFF_S)
                continue
            self.on_progress(got.sender.id, got.progress)
            if isinstance(got, NotReady) or got.table != self.table:
                self.not_ready = got.reason if isinstance(got, NotReady) else "wrong table"
                self.stop.wait(PACED_BACKOFF_S if self.received else NOT_READY_BACKOFF_S)
                continue
            self.not_ready = ""
            self.received += 1
            while not self.stop.is_set():
                try:
                    self.batches.put(got.batch, timeout=0.5)
                    break
                except queue.Full:
                    continue

    def _answer(self, replies: Any) -> SampleReply | NotReady | None:
        """A batch of this table from the answers if one decodes, else the first `not_ready`
        (all answers are read: the query ends with the last)."""
        batch = waiting = None
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                answer = codec.decode(reply.ok.payload.to_bytes(), self.limits,
                                      (SampleReply, NotReady))
            except codec.WireError as error:
                self.replies_rejected += 1
                if worth_logging(self.replies_rejected):
                    self.log.warning("rejected an answer to a %s sample query (%d so far): %s",
                                     self.table, self.replies_rejected, error)
                continue
            if isinstance(answer, SampleReply) and answer.table == self.table:
                batch = answer if batch is None else batch
            elif waiting is None:
                waiting = answer
        return batch if batch is not None else waiting

    def take(self) -> Batch | None:
        try:
            return self.batches.get_nowait()
        except queue.Empty:
            return None

    def join(self, timeout_s: float) -> None:
        for thread in self.threads:
            thread.join(timeout=timeout_s)
