"""What an actor does with its data while no replay server takes it: hold it, bounded.

Messages go straight out while a replay server is alive and not asking to hold. While a replay
server asks to hold (experience runs ahead of the learner: Algorithm 1's cadence), `publish`
blocks at once, so the actor stops acting within one message. While none is alive, messages
wait in a queue of at most `limit`, and when it is full `publish` blocks until a server returns
(a restart of the replay server loses no data). A stop ends the wait with the message queued,
for `flush` to send. The time spent waiting is counted by cause (`held_s`: the pace;
`no_replay_s`: no server). The sending itself is the shell's (`send(table, payload)`); this
class only decides when.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable

OUTBOX_LIMIT = 64  # messages held while no replay server is alive


class Outbox:
    def __init__(self, send: Callable[[str, bytes], None], stop: threading.Event,
                 limit: int = OUTBOX_LIMIT) -> None:
        self.send, self.stop, self.limit = send, stop, limit
        self.pending: collections.deque[tuple[str, bytes]] = collections.deque()
        self.replays: set[str] = set()
        self.holding = False  # a replay server asked to hold: experience runs ahead
        self.sent = {"d1": 0, "d2": 0}
        self.held_s = 0.0  # time publish waited because a replay server asked to hold
        self.no_replay_s = 0.0  # time it waited with its queue full and no server alive
        self._changed = threading.Condition()

    def replay_changed(self, ident: str, alive: bool) -> None:
        with self._changed:
            if alive:
                self.replays.add(ident)
            else:
                self.replays.discard(ident)
            self._changed.notify_all()

    def hold(self, holding: bool) -> None:
        with self._changed:
            self.holding = holding
            self._changed.notify_all()

    @property
    def held(self) -> int:
        return len(self.pending)

    @property
    def _open(self) -> bool:
        return bool(self.replays) and not self.holding

    def _send_pending(self) -> None:
        while self.pending and self._open:
            table, payload = self.pending.popleft()
            self.send(table, payload)
            self.sent[table] += 1

    def _may_queue(self) -> bool:
        if self.replays:
            return not self.holding
        return len(self.pending) < self.limit

    def publish(self, table: str, payload: bytes) -> None:
        """Send now, or queue; blocks while a replay server asks to hold, and while the queue
        is full and no replay server is alive."""
        with self._changed:
            while not self._may_queue() and not self.stop.is_set():
                holding = bool(self.replays)
                started = time.monotonic()
                self._changed.wait(0.5)
                waited = time.monotonic() - started
                if holding:
                    self.held_s += waited
                else:
                    self.no_replay_s += waited
            self.pending.append((table, payload))
            self._send_pending()

    def flush(self, timeout_s: float) -> int:
        """Send what is held if a replay server comes back within the timeout; returns how
        many messages are left undelivered."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self.holding = False  # stopping: no more experience follows
            while self.pending and not self.replays and time.monotonic() < deadline:
                self._changed.wait(0.2)
            self._send_pending()
            return len(self.pending)
