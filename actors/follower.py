"""Which parameter broadcasts an actor applies: the newest from the live learner.

Versions normally only grow, so a broadcast older than what the actor holds is ignored. Two
cases break that order, and both must not freeze the actor on stale parameters:

- a learner that (re)joins counts versions again from its checkpoint, which may be below what
  its dead predecessor sent: after `learner_joined`, the next parameters are taken whatever
  their version;
- a message can lie about its version (a forged broadcast with version 2**40 would make every
  real one look old): `check_live(version)` compares with what the live learner itself reports
  (its status or `params/latest`) and, when the actor is ahead of it, takes the next
  parameters whatever their version.
"""

from __future__ import annotations

import threading

from hdqn.common.transport.messages import Params


class ParameterFollower:
    def __init__(self) -> None:
        self.version = 0  # of the parameters applied
        self.resyncs = 0
        self._incoming: Params | None = None
        self._take_any = False
        self._lock = threading.Lock()

    def offer(self, message: Params) -> bool:
        """A decoded broadcast or `params/latest` answer arrived (any thread); False when it
        is ignored as no newer than what this actor holds."""
        with self._lock:
            newest = self._incoming.version if self._incoming else self.version
            if message.version > newest or self._take_any:
                self._incoming, self._take_any = message, False
                return True
            return False

    def learner_joined(self) -> None:
        with self._lock:
            self._take_any = True

    def check_live(self, live_version: int) -> int | None:
        """The live learner says its newest version is `live_version`. When this actor is
        ahead of it, the version it held (so it resyncs: the next parameters are taken, and
        pending ones are dropped); else None."""
        with self._lock:
            newest = self._incoming.version if self._incoming else self.version
            if newest <= live_version:
                return None
            self._incoming, self._take_any = None, True
            self.resyncs += 1
            return newest

    def take(self) -> Params | None:
        """The parameters to apply now, if any (the actor's own thread)."""
        with self._lock:
            message, self._incoming = self._incoming, None
            return message

    def applied(self, message: Params) -> None:
        with self._lock:
            self.version = message.version
