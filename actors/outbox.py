"""What an actor does with its data while no replay server takes it: hold it, bounded.

Messages go straight out while a replay server is reachable and not asking to hold. A server is
alive while its liveliness token is; it is reachable while it is alive and has answered a
status query within `silence_s`: across a partition between hosts the far router keeps the
server's token, and puts go nowhere, so only its silence tells. While a reachable server asks
to hold (experience runs ahead of the learner: Algorithm 1's cadence), or, when the actor is
paced, has not answered the latest round of queries (no answer, no permission to run ahead),
`publish` blocks at once, so the actor stops acting within one message. While none is
reachable, messages wait in a queue of at most `limit`, and when it is full `publish` blocks
until a server answers again (a restart of the replay server or a partition loses no data
past its detection). A stop ends the wait with the message queued, for `flush` to send. The
time spent waiting is counted by cause (`held_s`: the pace; `silent_s`: servers alive but not
answering; `no_replay_s`: none alive). The sending and the querying are the shell's
(`send(table, payload)`, `probed(answers)`); this class only decides when.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Mapping

OUTBOX_LIMIT = 64  # messages held while no replay server is reachable


class Outbox:
    def __init__(self, send: Callable[[str, bytes], None], stop: threading.Event,
                 limit: int = OUTBOX_LIMIT, silence_s: float = 3.0, paced: bool = False
                 ) -> None:
        self.send, self.stop, self.limit = send, stop, limit
        self.silence_s, self.paced = silence_s, paced
        self.pending: collections.deque[tuple[str, bytes]] = collections.deque()
        self.replays: set[str] = set()  # alive: their liveliness tokens are
        self.unreachable: set[str] = set()  # alive, but silent for silence_s
        self.went_unreachable = 0  # times an alive server was found silent
        self._answered_at: dict[str, float] = {}  # joining counts as an answer
        self._asks_hold: set[str] = set()  # their latest answer asked to hold
        self._unanswered: set[str] = set()  # missed the latest round of queries
        self._flushing = False  # stopping: no more experience follows, nothing holds
        self.sent = {"d1": 0, "d2": 0}
        # Messages sent after the last answer of a server then found unreachable: at most what
        # a partition lost (what it delivered after the link mended is in there too).
        self.sent_into_silence = {"d1": 0, "d2": 0}
        self._sent_at_answer: dict[str, dict[str, int]] = {}
        self.held_s = 0.0  # time publish waited because a replay server asked to hold
        self.silent_s = 0.0  # time it waited on alive servers that did not answer
        self.no_replay_s = 0.0  # time it waited with its queue full and no server alive
        self._changed = threading.Condition()

    def replay_changed(self, ident: str, alive: bool) -> None:
        with self._changed:
            if alive:
                self.replays.add(ident)
                self._answered(ident, time.monotonic())
            else:
                self.replays.discard(ident)
                self._answered_at.pop(ident, None)
                self._sent_at_answer.pop(ident, None)
            for members in (self.unreachable, self._asks_hold, self._unanswered):
                members.discard(ident)
            self._changed.notify_all()

    def probed(self, answers: Mapping[str, bool]) -> tuple[list[str], list[str]]:
        """One round of status queries: `answers` maps each replay server that answered to
        whether it asks to hold. Returns the alive servers that answer again after being found
        unreachable, and those found unreachable now (silent for `silence_s`)."""
        now = time.monotonic()
        back, silent = [], []
        with self._changed:
            for ident in self.replays:
                if ident in answers:
                    self._answered(ident, now)
                    self._unanswered.discard(ident)
                    if answers[ident]:
                        self._asks_hold.add(ident)
                    else:
                        self._asks_hold.discard(ident)
                    if ident in self.unreachable:
                        self.unreachable.discard(ident)
                        back.append(ident)
                else:
                    self._unanswered.add(ident)
                    if (ident not in self.unreachable
                            and now - self._answered_at[ident] >= self.silence_s):
                        self.unreachable.add(ident)
                        self.went_unreachable += 1
                        for table, count in self._sent_at_answer[ident].items():
                            self.sent_into_silence[table] += self.sent[table] - count
                        silent.append(ident)
            self._changed.notify_all()
        return back, silent

    def _answered(self, ident: str, now: float) -> None:
        self._answered_at[ident] = now
        self._sent_at_answer[ident] = dict(self.sent)

    @property
    def reachable(self) -> set[str]:
        return self.replays - self.unreachable

    @property
    def holding(self) -> bool:
        """A reachable server asks to hold (the pace)."""
        return (self.paced and not self._flushing
                and bool(self._asks_hold & self.reachable))

    @property
    def _awaiting_answer(self) -> bool:
        """Paced, and a reachable server missed the latest round: it gave no permission."""
        return (self.paced and not self._flushing
                and bool(self._unanswered & self.reachable))

    @property
    def held(self) -> int:
        return len(self.pending)

    @property
    def _open(self) -> bool:
        return bool(self.reachable) and not self.holding and not self._awaiting_answer

    def _send_pending(self) -> None:
        while self.pending and self._open:
            table, payload = self.pending.popleft()
            self.send(table, payload)
            self.sent[table] += 1

    def _may_queue(self) -> bool:
        if self.reachable:
            return self._open
        return len(self.pending) < self.limit

    def publish(self, table: str, payload: bytes) -> None:
        """Send now, or queue; blocks while a replay server asks to hold or, paced, owes an
        answer, and while the queue is full and no replay server is reachable."""
        with self._changed:
            while not self._may_queue() and not self.stop.is_set():
                paced_by_learner, alive = self.holding, bool(self.replays)
                started = time.monotonic()
                self._changed.wait(0.5)
                waited = time.monotonic() - started
                if paced_by_learner:
                    self.held_s += waited
                elif alive:
                    self.silent_s += waited
                else:
                    self.no_replay_s += waited
            self.pending.append((table, payload))
            self._send_pending()

    def flush(self, timeout_s: float) -> int:
        """Send what is held if a replay server is reachable within the timeout; returns how
        many messages are left undelivered."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            self._flushing = True
            while self.pending and not self.reachable and time.monotonic() < deadline:
                self._changed.wait(0.2)
            self._send_pending()
            return len(self.pending)
