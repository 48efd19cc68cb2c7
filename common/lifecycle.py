"""How every hdqn process stops: SIGINT and SIGTERM set an event its loops watch.

Nothing is torn down from inside a signal handler; the main loop sees the event, then closes
its Zenoh session (leaving a session open can keep a Python process from exiting) and writes
its checkpoint or snapshot on the normal exit path.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def stop_on_signals(on_signal: Callable[[str], None] | None = None,
                    ) -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM while the block runs; the old handlers come back after.

    `on_signal(name)` is called first when given (the launcher records why it stops).
    """
    stop = threading.Event()

    def handle(signum: int, _frame: object) -> None:
        if on_signal is not None:
            on_signal(signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, handle) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
