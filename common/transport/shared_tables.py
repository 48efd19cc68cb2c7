"""Replay tables a learner on the replay server's host maps read-only: the layout both sides use.

The replay server keeps D1's frame ring and D2's stacks in one file per table, in POSIX shared
memory (`/dev/shm`) or under `<run_dir>/replay/tables`, so that a frame crosses from the server
to a learner on its host once, when it is inserted: a sample answer then carries only where the
batch's frames lie (`FrameRefs`), and the learner gathers them itself (`gather`).

A file holds a header (magic, the server's token, the capacity) and, per slot, its generation
(the write count of the item it holds; -1 while the writer rewrites it) and the table's frame
arrays. The writer marks slots -1 before it rewrites them and sets their new write counts after,
so a reader that checks the generations after its gather sees any overwrite that raced it.
The file's name says whose it is: `hdqn+<run>+<server id>+<pid>+<token>+<table>` (`+` is in
no name, so it parses one way); the pid lets a later server of the run reclaim what a killed
one left (`reclaim`).
"""

from __future__ import annotations

import hashlib
import math
import mmap
import os
import re
import stat
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdqn.common.config import Config
from hdqn.common.transport.messages import Shapes

SHM_DIRECTORY = Path("/dev/shm")
MAGIC = b"HDQNTAB1"
_HEADER = np.dtype([("magic", "S8"), ("token", "<u8"), ("capacity", "<i8")])
_ALIGN = 4096
_NAME = re.compile(r"hdqn\+(?P<run>[A-Za-z0-9_.\-]{1,64})\+(?P<server>[A-Za-z0-9_.\-]{1,64})\+"
                   r"(?P<pid>[0-9]{1,10})\+(?P<token>[0-9a-f]{16})\+(?P<table>d1|d2)\Z")


class Unmappable(OSError):
    """A table file a learner cannot or must not map; the message says which and why."""


def host_identity() -> str:
    """Who can see the same /dev/shm: this boot of this machine and this mount namespace.

    A learner sends it with its sample requests; a replay server that finds its own answers
    with frame references instead of frames.
    """
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        mounts = os.stat("/proc/self/ns/mnt").st_ino
    except OSError:  # no /proc: claim no host, so every answer carries its frames
        return ""
    return hashlib.sha256(f"{boot}/{mounts}".encode()).hexdigest()[:32]


def shared_directory(config: Config) -> Path | None:
    """Where the run's table files are (`replay.shared_tables`; None: the tables are private)."""
    where = config.replay.shared_tables
    if where == "off":
        return None
    if where == "run_dir":
        return config.run.directory() / "replay" / "tables"
    return SHM_DIRECTORY


def table_arrays(table: str, shapes: Shapes) -> tuple[tuple[str, np.dtype, tuple[int, ...]], ...]:
    """The per-slot arrays a table keeps in its file: name, dtype and the shape of one slot."""
    frames = (("frames", np.dtype(np.uint8), shapes.frame),) if table == "d1" else (
        ("start_state", np.dtype(np.uint8), shapes.state),
        ("end_state", np.dtype(np.uint8), shapes.state))
    return (("generation", np.dtype("<i8"), ()), *frames)


def _offsets(table: str, shapes: Shapes, capacity: int) -> tuple[dict[str, int], int]:
    offsets, end = {}, _ALIGN
    for name, dtype, item in table_arrays(table, shapes):
        offsets[name] = end
        end += -(-capacity * dtype.itemsize * math.prod(item) // _ALIGN) * _ALIGN
    return offsets, end


def table_nbytes(table: str, shapes: Shapes, capacity: int) -> int:
    """The size of a table's file."""
    return _offsets(table, shapes, capacity)[1]


def file_name(run: str, server: str, token: int, table: str, pid: int | None = None) -> str:
    return f"hdqn+{run}+{server}+{os.getpid() if pid is None else pid}+{token:016x}+{table}"


def _views(buffer: mmap.mmap, table: str, shapes: Shapes, capacity: int,
           ) -> dict[str, np.ndarray]:
    offsets, _ = _offsets(table, shapes, capacity)
    return {name: np.frombuffer(buffer, dtype, capacity * math.prod(item), offsets[name])
            .reshape(capacity, *item) for name, dtype, item in table_arrays(table, shapes)}


@dataclass
class TableFile:
    """One table's file as its owner holds it: writable arrays, unlinked on `remove` (or when
    the owner drops it or exits; a kill -9 leaves it to `reclaim`)."""

    path: Path
    token: int
    arrays: dict[str, np.ndarray]

    def __post_init__(self) -> None:
        weakref.finalize(self, self.path.unlink, missing_ok=True)

    @property
    def name(self) -> str:
        return self.path.name

    def remove(self) -> None:
        """Unlink the file; mappings that still use it (a learner's) stay valid until dropped."""
        self.path.unlink(missing_ok=True)


def create_table_file(directory: Path, name: str, token: int, table: str, shapes: Shapes,
                      capacity: int) -> TableFile:
    """A new, zeroed table file, its space reserved now (a full /dev/shm fails here with
    ENOSPC, not later with SIGBUS), readable and writable by its owner only."""
    path = Path(directory) / name
    size = table_nbytes(table, shapes, capacity)
    descriptor = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
                         | os.O_CLOEXEC, 0o600)
    try:
        os.posix_fallocate(descriptor, 0, size)
        buffer = mmap.mmap(descriptor, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
    except OSError:
        path.unlink(missing_ok=True)
        raise
    finally:
        os.close(descriptor)
    header = np.frombuffer(buffer, _HEADER, 1)
    header["token"], header["capacity"] = token, capacity
    header["magic"] = MAGIC  # last: the file is whole
    return TableFile(path, token, _views(buffer, table, shapes, capacity))


def map_table_file(directory: Path, name: str, token: int, run: str, table: str,
                   shapes: Shapes) -> dict[str, np.ndarray]:
    """A table file of this run's replay server mapped read-only, or Unmappable.

    Only a file named for this run and table, a regular file (not a link) owned by this user
    and writable by nobody else, with the token the server's answer gave, is mapped.
    """
    found = _NAME.match(name)
    if found is None or found["run"] != run or found["table"] != table \
            or int(found["token"], 16) != token:
        raise Unmappable(f"{name[:120]!r} is not a {table} table file of run {run!r}")
    path = Path(directory) / name
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as error:
        raise Unmappable(f"{path}: {error.strerror}") from None
    try:
        info = os.fstat(descriptor)
        if not stat.S_ISREG(info.st_mode) or info.st_uid != os.getuid() \
                or info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise Unmappable(f"{path}: not a regular file of this user that only it can write")
        buffer = mmap.mmap(descriptor, 0, mmap.MAP_SHARED, mmap.PROT_READ)
    except (OSError, ValueError) as error:
        if isinstance(error, Unmappable):
            raise
        raise Unmappable(f"{path}: {error}") from None
    finally:
        os.close(descriptor)
    header = np.frombuffer(buffer, _HEADER, 1)[0] if len(buffer) >= _HEADER.itemsize else None
    if header is None or header["magic"] != MAGIC or int(header["token"]) != token:
        raise Unmappable(f"{path}: not the table file the answer named (header or token)")
    capacity = int(header["capacity"])
    if not 1 <= capacity < 2**31 or len(buffer) != table_nbytes(table, shapes, capacity):
        raise Unmappable(f"{path}: its size does not fit {table} of capacity {capacity}")
    return _views(buffer, table, shapes, capacity)


def reclaim(directory: Path, run: str, server: str) -> list[Path]:
    """Unlink the table files earlier servers of this run and id left behind (killed before
    they could remove them): those whose process is gone. Returns what was removed."""
    removed = []
    directory = Path(directory)
    if not directory.is_dir():
        return removed
    for path in directory.glob(f"hdqn+{run}+{server}+*"):
        found = _NAME.match(path.name)
        if found is None or found["run"] != run or found["server"] != server:
            continue
        pid = int(found["pid"])
        if pid != os.getpid() and not _alive(pid) and path.lstat().st_uid == os.getuid():
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def gather(table: str, arrays: dict[str, np.ndarray], slots: np.ndarray,
           out: np.ndarray | None = None) -> np.ndarray:
    """A batch's `frames` from a table's arrays: D1's distinct frames at `slots`, or D2's
    start stacks then end stacks of the items at `slots`; into `out` (e.g. pinned) if given.

    The slots must lie in the table (the caller checks): numpy's bounds-checking take buffers
    its output, three times slower here.
    """
    if table == "d1":
        if out is None:
            out = np.empty((len(slots), *arrays["frames"].shape[1:]), np.uint8)
        return np.take(arrays["frames"], slots, axis=0, out=out, mode="clip")
    start = arrays["start_state"]
    n, stack = len(slots), start.shape[1]
    if out is None:
        out = np.empty((2 * n * stack, *start.shape[2:]), start.dtype)
    halves = out.reshape(2, n, *start.shape[1:])
    np.take(start, slots, axis=0, out=halves[0], mode="clip")
    np.take(arrays["end_state"], slots, axis=0, out=halves[1], mode="clip")
    return out


def frame_rows(table: str, shapes: Shapes, n_slots: int) -> int:
    """How many rows of frames a batch gathered from `n_slots` slots has."""
    return n_slots if table == "d1" else 2 * n_slots * shapes.stack


# most_frame_rows' n_step for a bound that holds whatever D1's window length: every window of
# more than one step ends in a stack of its own.
ANY_WINDOW = 2


def most_frame_rows(table: str, shapes: Shapes, batch_size: int, n_step: int = 1) -> int:
    """The most rows of frames a batch of `batch_size` gathers: D1's distinct frames (every
    transition's stack and the next frame; with windows of more than one step, the stack at
    the window's end, whatever the window's length), D2's start and end stacks."""
    if table == "d2":
        return 2 * batch_size * shapes.stack
    return batch_size * (shapes.stack + 1 if n_step == 1 else 2 * shapes.stack)


def batch_frame_rows(table: str, shapes: Shapes, batch_size: int, frame_count: int) -> int:
    """The rows of the buffers a batch of `frame_count` distinct frames is gathered into: the
    one-step bound where it fits, else the bound of D1's windows. The replay server alone
    decides the windows (`learner.n_step` in its config); a receiver sizes from the answer."""
    one_step = most_frame_rows(table, shapes, batch_size)
    if frame_count <= one_step:
        return one_step
    return most_frame_rows(table, shapes, batch_size, ANY_WINDOW)
