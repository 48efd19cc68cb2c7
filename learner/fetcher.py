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

On the replay server's host (`SharedTables`, given when `learner.shared_tables` is on) the
requests name this host, and the server answers where the batch's frames lie in its table
files instead of the frames: the fetcher maps those files read-only (again when a restarted
server names new ones), gathers the frames itself, and checks after the gather that no slot was
overwritten meanwhile; a batch that raced the ring's writer is counted (`raced`) and asked for
again, never queued. A file it cannot or must not map makes it ask for whole frames from then
on (`fell_back`), as a learner on another host does. One query asks for several batches
(`learner.query_transitions`), gathered one at a time, each once the last is queued, into
reused buffers (`FrameBuffers`); the server draws none the ring's writer reaches within
`replay.shared_tables_margin` writes, so gathering late costs no race. The gathering happens
in these threads, so the next batches are
ready while the learner updates on the current one; a CUDA learner gathers into pinned memory
and these threads move the frames to the device too (`DeviceMover`), so the device does not
wait for the host.
"""

from __future__ import annotations

import collections
import ctypes
import dataclasses
import itertools
import queue
import threading
import weakref
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from hdqn.common.config import LearnerConfig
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
    Shapes,
    SharedSampleReply,
)
from hdqn.common.transport.shared_tables import (
    Unmappable,
    batch_frame_rows,
    frame_rows,
    gather,
    host_identity,
    map_table_file,
)

NOT_READY_BACKOFF_S = 0.2  # before a table first answers a batch: it is filling up
PACED_BACKOFF_S = 0.02  # after: it waits for experience the paced actors are making now
QUERY_TIMEOUT_S = 10.0
MAPPED_FILES = 2  # per table: the current server's, and a restarted one's before it


class DeviceMover:
    """Moves a gathered batch's frames (in pinned memory) to a CUDA device on a stream of its
    own, so the copy overlaps the update running on the default stream; the fetcher thread
    waits for its copy, so a queued batch is ready to use."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.stream = torch.cuda.Stream(device)
        self.compute = torch.cuda.default_stream(device)

    def __call__(self, batch: Batch) -> Batch:
        with torch.cuda.stream(self.stream):
            frames = torch.from_numpy(batch.frames).to(self.device, non_blocking=True)
        frames.record_stream(self.compute)  # freed only once the update that reads it is done
        self.stream.synchronize()
        return dataclasses.replace(batch, frames=frames)


class FrameBuffers:
    """Arrays that gathered frames go into, reused: a fresh one per batch (megabytes, zeroed
    by the kernel, or pinned by CUDA) costs more than the gather into it.

    A lease is a ctypes view of a pooled buffer: every array and tensor made from it keeps it
    alive, and once the last is gone (the learner is done with the batch) `weakref.finalize`
    puts the buffer back, so a batch still in use is never written over. A lease finding no
    idle buffer allocates one: there are never more of a shape than the batches once in use
    together (a learner's fetchers hold at most `learner.prefetch` answers and a queue of
    batches; D1 has two shapes, one-step and windowed).
    """

    def __init__(self, allocate: Callable[[tuple[int, ...]], np.ndarray] | None) -> None:
        self.allocate = allocate or (lambda shape: np.empty(shape, np.uint8))
        self.allocated = 0  # buffers made, not reused
        self._idle: collections.defaultdict[tuple[int, ...], list[np.ndarray]] = \
            collections.defaultdict(list)
        # Reentrant: the garbage collector may end a lease (and give its buffer back) inside.
        self._lock = threading.RLock()

    def lease(self, shape: tuple[int, ...]) -> np.ndarray:
        with self._lock:
            idle = self._idle[shape]
            buffer = idle.pop() if idle else None
        if buffer is None:
            buffer = self.allocate(shape)
            self.allocated += 1
        view = (ctypes.c_uint8 * buffer.size).from_buffer(buffer)
        weakref.finalize(view, self._give_back, shape, buffer).atexit = False
        return np.frombuffer(view, np.uint8).reshape(shape)

    def _give_back(self, shape: tuple[int, ...], buffer: np.ndarray) -> None:
        with self._lock:
            self._idle[shape].append(buffer)


class SharedTables:
    """The replay server's table files as this learner maps them, read-only, by file name.

    `allocate(shape)` makes the arrays batches' frames are gathered into (pinned memory for a
    CUDA learner), reused through `FrameBuffers`; the newest MAPPED_FILES files per table stay
    mapped.
    """

    def __init__(self, directory: Path, run: str, shapes: Shapes,
                 allocate: Callable[[tuple[int, ...]], np.ndarray] | None = None) -> None:
        self.directory, self.run, self.shapes = directory, run, shapes
        self.buffers = FrameBuffers(allocate)
        self.host = host_identity()
        self.remaps = 0  # files mapped (a restarted server names new ones)
        self._mapped: dict[str, collections.OrderedDict[str, dict[str, np.ndarray]]] = {
            "d1": collections.OrderedDict(), "d2": collections.OrderedDict()}
        self._lock = threading.Lock()

    def _arrays(self, reply: SharedSampleReply) -> dict[str, np.ndarray]:
        with self._lock:
            mapped = self._mapped[reply.table]
            arrays = mapped.get(reply.file)
            if arrays is None:
                arrays = map_table_file(self.directory, reply.file, reply.token, self.run,
                                        reply.table, self.shapes)
                mapped[reply.file] = arrays
                self.remaps += 1
                while len(mapped) > MAPPED_FILES:
                    mapped.popitem(last=False)  # unmapped once no gather uses it
            return arrays

    def gather(self, reply: SharedSampleReply) -> Iterator[Batch | None]:
        """The reply's batches one at a time, each gathered from the mapped table into a buffer
        of its own when asked for and checked after: None for a batch a slot of which was
        overwritten meanwhile. A caller that is done with a batch before it asks for the next
        lets the next reuse its buffer, still in the cache. Unmappable (at the first) when the
        file cannot be used or the reply names slots beyond it."""
        arrays = self._arrays(reply)
        refs, ends = reply.refs, np.cumsum(reply.frame_counts).tolist()
        if int(refs.slots.max()) >= len(arrays["generation"]):
            raise Unmappable(f"{reply.file}: the answer names slots beyond the table")
        # Buffers have one shape per table, batch size and window, so each is reused.
        shape = (batch_frame_rows(reply.table, self.shapes, reply.batch_size,
                                  int(reply.frame_counts.max())), *self.shapes.frame)
        for part, (start, end) in enumerate(zip([0, *ends[:-1]], ends, strict=True)):
            slots = refs.slots[start:end]
            rows = frame_rows(reply.table, self.shapes, end - start)
            frames = gather(reply.table, arrays, slots, self.buffers.lease(shape)[:rows])
            raced = not np.array_equal(arrays["generation"][slots],  # after the gather
                                       refs.generations[start:end])
            yield None if raced else reply.batch(part, frames)
            del frames  # the caller's batch alone keeps the buffer from the pool


def batches_per_query(batch_size: int, transitions: int, most: int) -> int:
    """How many batches a same-host query asks for (`learner.query_transitions`): one query
    (its round trip, its decoding, the server's draw) serves many small batches."""
    return min(most, max(1, transitions // batch_size))


class Fetcher:
    """Keeps `in_flight` sample queries of one table outstanding; batches wait, bounded."""

    def __init__(self, session: zenoh.Session, keys: Keys, sender: Sender, table: str,
                 batch_size: int, in_flight: int, limits: codec.WireLimits,
                 stop: threading.Event, log: Any,
                 on_progress: Callable[[str, ReplayProgress], None],
                 wanted: Callable[[], bool] = lambda: True,
                 shared: SharedTables | None = None,
                 move: Callable[[Batch], Batch] | None = None,
                 query_transitions: int = LearnerConfig.query_transitions) -> None:
        self.session, self.keys, self.sender, self.table = session, keys, sender, table
        self.batch_size, self.limits, self.stop, self.log = batch_size, limits, stop, log
        self.on_progress, self.wanted = on_progress, wanted
        self.shared, self.move = shared, move  # move: frames gathered to the device ahead
        self.host = shared.host if shared is not None else ""  # "" asks for whole frames
        self.count = batches_per_query(batch_size, query_transitions, limits.max_batches)
        self.batches: queue.Queue[Batch] = queue.Queue(maxsize=in_flight)
        self.not_ready = ""
        self.failures = 0
        self.received = 0
        self.replies_rejected = 0  # answers that did not decode
        self.gathered = 0  # batches gathered from the shared tables
        self.raced = 0  # of those, batches a write overtook: dropped, asked for again
        self.fell_back = ""  # why this fetcher asks for whole frames although on the host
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
            request = SampleRequest(self.sender, self.table, self.batch_size, next(self._ids),
                                    self.host, self.count if self.host else 1)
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
            if isinstance(got, SampleReply):
                self._queue(got.batch)
            else:
                self._queue_gathered(got)

    def _queue(self, batch: Batch) -> None:
        self.received += 1
        while not self.stop.is_set():
            try:
                self.batches.put(batch, timeout=0.5)
                return
            except queue.Full:
                continue

    def _queue_gathered(self, reply: SharedSampleReply) -> None:
        """Queue the reply's batches gathered from the shared table (and moved, if so asked);
        one that raced the writer is counted and dropped, and the next query asks again. A
        table this fetcher cannot use makes every later request ask for whole frames."""
        if self.shared is None:
            return
        try:
            for batch in self.shared.gather(reply):
                if self.stop.is_set():
                    return
                if batch is None:
                    self.raced += 1
                    if worth_logging(self.raced):
                        self.log.info("%s: %d batches raced the replay ring's writer, asked "
                                      "again", self.table, self.raced)
                    continue
                self.gathered += 1
                self._queue(batch if self.move is None else self.move(batch))
        except Unmappable as error:
            if not self.fell_back:
                self.log.warning("%s: cannot use the replay server's shared table (%s); asking "
                                 "for whole frames from now on", self.table, error)
            self.fell_back, self.host = str(error), ""

    def _answer(self, replies: Any) -> SampleReply | SharedSampleReply | NotReady | None:
        """A batch of this table from the answers if one decodes, else the first `not_ready`
        (all answers are read: the query ends with the last)."""
        batch = waiting = None
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                answer = codec.decode(reply.ok.payload.to_bytes(), self.limits,
                                      (SampleReply, SharedSampleReply, NotReady))
            except codec.WireError as error:
                self.replies_rejected += 1
                if worth_logging(self.replies_rejected):
                    self.log.warning("rejected an answer to a %s sample query (%d so far): %s",
                                     self.table, self.replies_rejected, error)
                continue
            if isinstance(answer, (SampleReply, SharedSampleReply)) \
                    and answer.table == self.table:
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
