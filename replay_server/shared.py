"""The replay server's tables moved into files a learner on its host maps (`replay.shared_tables`).

The server owns the files: it reclaims what a killed server of the same run and id left, creates
one file per table with its space reserved (so a full /dev/shm is a config error at start, never
a SIGBUS later), moves the tables' frames into them, and removes them when it stops. Within
`replay.shared_tables_max_mib` and the directory's free space, or ConfigError naming the key;
under `auto` a table set that does not fit stays in the process's memory, logged.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Any

from hdqn.common.config import Config, ConfigError
from hdqn.common.transport.messages import Shapes
from hdqn.common.transport.shared_tables import (
    TableFile,
    create_table_file,
    file_name,
    reclaim,
    shared_directory,
    table_nbytes,
)
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from hdqn.replay_server.rate_limiter import configured_ratio

_MIB = 2**20


def share_tables(config: Config, shapes: Shapes, server: str, token: int,
                 stores: dict[str, D1Table | D2Table], log: Any) -> dict[str, TableFile]:
    """Move each table's frames into a new file of this run; {} where they stay private."""
    directory = shared_directory(config)
    if directory is None:
        return {}
    where, run = config.replay.shared_tables, config.run.name
    if where == "run_dir":
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    for path in reclaim(directory, run, server):
        log.info("removed %s, left by a replay server that is gone", path)
    needed = {name: table_nbytes(name, shapes, store.capacity) for name, store in stores.items()}
    total = sum(needed.values())
    bound = config.replay.shared_tables_max_mib * _MIB
    free = _free_bytes(directory)
    problem = None
    if total > bound:
        problem = (f"replay.shared_tables_max_mib: the tables need {total / _MIB:.0f} MiB, more "
                   f"than the {bound // _MIB} MiB allowed")
    elif free is not None and total > free:
        problem = (f"replay.shared_tables: the tables need {total / _MIB:.0f} MiB, {directory} "
                   f"has {free / _MIB:.0f} MiB free")
    files: dict[str, TableFile] = {}
    if problem is None:
        try:
            for name, store in stores.items():
                files[name] = create_table_file(directory, file_name(run, server, token, name),
                                                token, name, shapes, store.capacity)
        except OSError as error:
            for made in files.values():
                made.remove()
            files = {}
            if error.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise ConfigError(f"replay.shared_tables: cannot create a table file in "
                                  f"{directory}: {error.strerror}") from None
            problem = (f"replay.shared_tables: {directory} has no room for the tables' "
                       f"{total / _MIB:.0f} MiB")
    if problem is not None:
        if where != "auto":
            raise ConfigError(f"{problem}; lower replay.d1_capacity or replay.d2_capacity, or "
                              f"set replay.shared_tables=off")
        log.warning("%s: the tables stay in this process's memory, and every sample answer "
                    "carries its frames", problem)
        return {}
    for name, store in stores.items():
        store.place(files[name].arrays)
    log.info("tables shared in %s (%.0f MiB)", directory, total / _MIB)
    return files


def _free_bytes(directory: Path) -> int | None:
    try:
        info = os.statvfs(directory)
    except OSError:
        return None
    return info.f_bavail * info.f_frsize


def shared_margin(config: Config, table: str, capacity: int, writes_per_env_step: float) -> int:
    """The writes ahead of a shared ring's writer that same-host answers draw nothing from, so
    the batches a learner gathers late are intact: `replay.shared_tables_margin` of the ring,
    and at least twice what a learner held to the cadence holds ahead (`learner.prefetch`
    answers of `learner.query_transitions` and a batch, over the samples asked per env step,
    times the ring's writes per env step: about 1 for D1's frames, 1 / option length for D2),
    at most a quarter of the ring."""
    margin = int(config.replay.shared_tables_margin * capacity)
    ratio = configured_ratio(config, table)
    if config.replay.pacing != "off" and ratio > 0:
        learner = config.learner
        held = learner.prefetch * (learner.query_transitions + learner.batch_size)
        margin = max(margin, int(2 * held / ratio * writes_per_env_step))
    return min(margin, capacity // 4)
