"""A damaged checkpoint or snapshot falls back to the one before it, said in one log line and
counted; one of another run stays a refusal; a full disk keeps the previous file whole.

The full-disk tests mount a small tmpfs of their own (as root, or skip) and unmount it after.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.harness.local_processes import hdqn_command
from hdqn.common.model.checkpoint import (
    CheckpointError,
    checkpoints_newest_first,
    load_checkpoint,
    load_newest_sound,
    save_checkpoint,
)
from hdqn.common.transport.messages import Sender
from hdqn.learner.core import Learner
from hdqn.replay_server.service import ReplayService
from hdqn.replay_server.snapshot import load_snapshot, previous_path
from tests.conftest import MONTEZUMA, segment, transitions

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CPU = torch.device("cpu")
LOG = logging.getLogger("test")
MINIGRID = ("--profile", "test", "--domain", "minigrid")


def truncate(path: Path) -> None:
    """What a crash of a copy or a bad disk leaves: the first half of the file."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def learner_core(domain: str = "minigrid") -> Learner:
    config = load_config(None, [f"run.domain={domain}"], "test")
    torch.manual_seed(0)
    return Learner(config, make_domain(config), CPU)


def save_versions(directory: Path, versions: list[int], domain: str = "minigrid") -> list[Path]:
    """One checkpoint of a real learner per version, in order."""
    core = learner_core(domain)
    paths = []
    for version in versions:
        state = core.checkpoint_state()
        state["counters"]["param_version"] = version
        state["counters"]["env_steps"] = 100 * version
        paths.append(save_checkpoint(directory, **state))
    return paths


# --- checkpoints -------------------------------------------------------------------------

def test_the_newest_sound_checkpoint_is_used_and_the_damaged_ones_are_named(tmp_path):
    paths = save_versions(tmp_path, [1, 2, 3])
    assert checkpoints_newest_first(tmp_path) == paths[::-1]
    path, state, damaged = load_newest_sound(tmp_path)
    assert (path, state["counters"]["param_version"], damaged) == (paths[2], 3, [])

    truncate(paths[2])
    data = bytearray(paths[1].read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte in a tensor: only the digest sees it
    paths[1].write_bytes(bytes(data))
    path, state, damaged = load_newest_sound(tmp_path)
    assert path == paths[0] and state["counters"]["param_version"] == 1
    assert [bad for bad, _ in damaged] == [paths[2], paths[1]]
    assert all(str(bad) in why for bad, why in damaged)

    truncate(paths[0])
    with pytest.raises(CheckpointError, match="every checkpoint is damaged"):
        load_newest_sound(tmp_path)
    assert load_newest_sound(tmp_path / "none") is None


def test_a_learner_resumes_from_the_checkpoint_before_a_damaged_newest_one(tmp_path):
    checkpoints = tmp_path / "fell-back" / "checkpoints"
    paths = save_versions(checkpoints, [4, 5, 6])
    truncate(paths[2])
    foreign = tmp_path / "foreign" / "checkpoints"
    foreign_paths = save_versions(foreign, [7], domain="montezuma")
    save_versions(foreign, [8])  # the newest of the run, damaged below
    newest_of_foreign = checkpoints_newest_first(foreign)[0]
    truncate(newest_of_foreign)

    runs = [subprocess.Popen(hdqn_command("learner", "--mode", "peer", *MINIGRID, "--set",
                                          f"run.run_dir={folder.parent}", "--max-updates", "0"),
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for folder in (checkpoints, foreign)]
    try:
        outputs = [run.communicate(timeout=240)[0] for run in runs]
    finally:
        for run in runs:
            if run.poll() is None:
                run.kill()
                run.wait(timeout=10)

    fell_back, refused = outputs
    assert runs[0].returncode == 0, fell_back
    saved_on_exit = checkpoints_newest_first(checkpoints)[0]
    assert saved_on_exit not in paths
    assert load_checkpoint(saved_on_exit)["counters"]["env_steps"] == 500  # from paths[1]
    naming = [line for line in fell_back.splitlines() if paths[2].name in line]
    assert len(naming) == 1 and str(paths[1]) in naming[0], fell_back
    assert "Traceback" not in fell_back

    # Past the damaged newest, one of another run (Montezuma's goals) is a refusal, not a
    # file to skip: exit 4, one line, and nothing written over the run's checkpoints.
    assert runs[1].returncode == 4, refused
    assert "written for goals" in refused.splitlines()[-1], refused
    assert "Traceback" not in refused
    assert checkpoints_newest_first(foreign) == [newest_of_foreign, *foreign_paths]


# --- replay snapshots ----------------------------------------------------------------------

def replay_service(run_dir: Path) -> ReplayService:
    small = ["replay.d1_capacity=200", "replay.d1_min_size=20", "replay.d2_capacity=50",
             "replay.d2_min_size=2"]
    config = load_config(None, [f"run.run_dir={run_dir}", *small], "test")
    return ReplayService(config, MONTEZUMA, Sender("default", "replay", "0"), LOG)


def fill(replay: ReplayService, rng: np.random.Generator, episode: int, steps: int) -> None:
    for start in range(0, steps, 10):
        replay.insert(segment(rng, min(10, steps - start), start, episode=episode,
                              episode_end=start + 10 >= steps))
    replay.insert(transitions(rng, 2))


def test_a_damaged_or_missing_newest_snapshot_restores_the_previous_one(tmp_path):
    rng = np.random.default_rng(0)
    replay = replay_service(tmp_path)
    fill(replay, rng, 1, 30)
    replay.snapshot()
    first = {name: len(t.storage) for name, t in replay.tables.items()}
    fill(replay, rng, 2, 20)
    replay.snapshot()
    newest, previous = replay.snapshot_path, previous_path(replay.snapshot_path)
    assert sorted(p.name for p in newest.parent.iterdir()) == [newest.name, previous.name]
    assert len(load_snapshot(previous)[0]["d1"]) == first["d1"]

    restored = replay_service(tmp_path).status()
    assert (restored["restored_from"], restored["fallbacks"]) == (newest.name, 0)
    assert restored["restored"]["d1"] == first["d1"] + 20

    truncate(newest)
    fell_back = replay_service(tmp_path).status()
    assert (fell_back["restored_from"], fell_back["fallbacks"]) == (previous.name, 1)
    assert fell_back["restored"] == first

    newest.unlink()
    assert replay_service(tmp_path).status()["restored"] == first

    truncate(previous)
    with pytest.raises(ValueError, match="cannot be restored"):
        replay_service(tmp_path)
    previous.unlink()
    assert replay_service(tmp_path).status()["restored_from"] == ""


# --- a full disk ---------------------------------------------------------------------------

@contextlib.contextmanager
def small_tmpfs(root: Path, size: str) -> Iterator[Path]:
    """A tmpfs of `size` mounted at root/disk for the block, unmounted after."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mount_point = root / "disk"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs",
                              str(mount_point)], capture_output=True, text=True, timeout=30)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {mounted.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", str(mount_point)], check=True, timeout=30)


def fill_disk(folder: Path) -> None:
    """Write zeros into folder until the disk is full."""
    with contextlib.suppress(OSError), open(folder / "filler", "wb") as handle:
        for _ in range(10_000):
            handle.write(bytes(1 << 16))
            handle.flush()


def test_a_full_disk_fails_a_checkpoint_and_keeps_the_previous_one_whole(tmp_path):
    with small_tmpfs(tmp_path, "4m") as disk:
        checkpoints = disk / "checkpoints"
        saved = save_versions(checkpoints, [1])
        fill_disk(disk)
        with pytest.raises(OSError) as caught:
            save_versions(checkpoints, [2])
        assert caught.value.errno == errno.ENOSPC
        assert sorted(checkpoints.iterdir()) == saved  # no partial file left
        path, state, damaged = load_newest_sound(checkpoints)
        assert (path, state["counters"]["param_version"], damaged) == (saved[0], 1, [])


def test_a_full_disk_fails_a_snapshot_and_keeps_both_previous_files_whole(tmp_path):
    with small_tmpfs(tmp_path, "40m") as disk:
        rng = np.random.default_rng(1)
        replay = replay_service(disk)
        fill(replay, rng, 1, 30)
        replay.snapshot()
        fill(replay, rng, 2, 30)
        replay.snapshot()
        newest, previous = replay.snapshot_path, previous_path(replay.snapshot_path)
        before = {path: path.read_bytes() for path in (newest, previous)}
        fill_disk(disk)
        fill(replay, rng, 3, 30)
        with pytest.raises(OSError) as caught:
            replay.snapshot()
        assert caught.value.errno == errno.ENOSPC
        assert sorted(newest.parent.iterdir()) == sorted(before)
        assert all(path.read_bytes() == data for path, data in before.items())
        assert replay_service(disk).status()["restored_from"] == newest.name
