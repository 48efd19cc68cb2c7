"""The failures a user can cause, one exception type per kind, importable without torch or Zenoh.

A module raises the kind with a message that says what happened and what to do; `hdqn`'s main
(`common/cli.py`) turns it into one line on stderr and the kind's exit code, the same for
every command. Modules with their own error types (`CheckpointError`, `ZenohSetupError`,
`ActorMismatch`) derive them from these kinds, so catching and re-raising is never needed.
"""

from __future__ import annotations

import errno
import os

# OSError numbers that mean the disk (or the user's quota on it) is full
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
# OSError numbers of a path that cannot be written as given: the user names another
BAD_PATH = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOTDIR, errno.EISDIR, errno.EEXIST)


class Failure(Exception):
    """A failure the user can put right; the message names what to do."""


class BadInput(Failure):
    """An argument, option or input file that cannot be used as given."""


class Misfit(Failure):
    """A process whose config does not fit the run it joins (another profile, domain, agent
    or frame stack)."""


class AlreadyRunning(Failure):
    """The run already has the one process of this role (a learner)."""


class CheckpointUnusable(Failure):
    """A checkpoint that is missing, not a checkpoint, corrupted, or of another domain, agent,
    goal set or network shape."""


class RouterUnreachable(Failure):
    """No Zenoh session: the router is not there, or refuses this process."""


class ProcessMissing(Failure):
    """A process the command needs is not alive in the run."""


class PortInUse(Failure):
    """A port to listen on that another process holds."""


class DiskFull(Failure):
    """No space left where a checkpoint, snapshot, run directory or output goes."""


def no_space(where: str | None) -> DiskFull:
    """The DiskFull of a write to `where` (None: not known), saying what to do."""
    return DiskFull(f"no space left on the device{f' of {where}' if where else ''}: free some, "
                    f"or point this command's output elsewhere (its --out, --video, --run-dir "
                    f"or run.run_dir)")


def out_of_space(folder: str | os.PathLike) -> bool:
    """Whether the file system of `folder` has (next to) no room left for this user, to tell
    a full disk from other reasons a tool's write failed."""
    stat = os.statvfs(folder)
    return stat.f_bavail * stat.f_frsize < 2**20
