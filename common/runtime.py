"""How every hdqn process lives: tagged log lines, stopping on signals, atomic files.

Nothing is torn down from inside a signal handler: SIGINT and SIGTERM set an event the main
loop watches; it then closes its Zenoh session (a session left open can keep a Python process
from exiting) and writes its checkpoint or snapshot on the normal exit path. Those files are
written with `atomic_write`, so a crash leaves the old file or the new one, never half of one.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

TEMPORARY_SUFFIX = ".partial"
TRIM_EVERY_S = 2.0


def process_logger(role: str, ident: str) -> logging.LoggerAdapter:
    """A logger whose every line starts with `[role/id]`."""

    class _Tagged(logging.LoggerAdapter):
        def process(self, msg, kwargs):
            return f"[{role}/{ident}] {msg}", kwargs

    return _Tagged(logging.getLogger(f"hdqn.{role}"), {})


def worth_logging(count: int) -> bool:
    """True for the 1st, 10th, 100th... occurrence of something counted, so that a flood of
    bad input cannot flood the log."""
    return count >= 1 and count == 10 ** (len(str(count)) - 1)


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


@contextlib.contextmanager
def atomic_write(path: str | Path, private: bool = False) -> Iterator[BinaryIO]:
    """A file handle whose contents replace `path` only once the block ends without error.

    The data goes to a temporary file beside `path`, is fsynced, renamed over `path`, and the
    rename is fsynced too; leftovers of a crashed write end in TEMPORARY_SUFFIX. A `private`
    file (credentials) is readable by its owner only from its creation on.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}{TEMPORARY_SUFFIX}")
    temporary.unlink(missing_ok=True)  # a leftover keeps its mode: start from a new file
    try:
        created = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL,
                          0o600 if private else 0o666)
        with os.fdopen(created, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except OSError as error:  # a write names no file: say which one (a full disk, say)
        error.filename = error.filename or str(path)
        raise
    finally:
        temporary.unlink(missing_ok=True)
    descriptor = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def remove_partial_writes(folder: str | Path) -> None:
    """Delete what crashed `atomic_write`s left in `folder`."""
    for leftover in Path(folder).glob(f".*{TEMPORARY_SUFFIX}"):
        leftover.unlink(missing_ok=True)


def return_free_memory_periodically(interval_s: float = TRIM_EVERY_S) -> bool:
    """Hand the memory glibc's malloc holds free back to the system every `interval_s`, from a
    daemon thread; False where the C library has no `malloc_trim` (not glibc).

    Zenoh reassembles every message in each process it passes through, a broadcast being 13.5 MB;
    glibc raises its mmap threshold after the first such buffer is freed, so the later ones
    come from its per-thread arenas, which keep them once freed. A router's RSS so stepped up by
    a broadcast's worth at a burst (another process's restart) and stayed: +22% and +27% in a
    30-minute soak. Trimming returns those pages (a router left quiet after bursts and restarts:
    19 MiB of RssAnon, against 41-58 MiB untrimmed).
    """
    name = ctypes.util.find_library("c")
    trim = getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    if trim is None:
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int

    def loop() -> None:
        while True:
            time.sleep(interval_s)
            trim(0)

    threading.Thread(target=loop, name="malloc-trim", daemon=True).start()
    return True
