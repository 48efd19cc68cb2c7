"""Snapshots: what is restored equals what was saved; a damaged file is refused, never unpickled."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from hdqn.common.transport.messages import Sender, Shapes
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from hdqn.replay_server.snapshot import load_snapshot, previous_path, save_snapshot
from tests.conftest import segment as random_segment
from tests.conftest import transitions

SMALL_SHAPES = Shapes((3, 3), 4, 18, 6)
SMALL = SMALL_SHAPES.frame


def segment(rng, actor: str, episode: int, first_step: int, n: int, end: bool):
    return random_segment(rng, n, first_step, SMALL_SHAPES, Sender("r", "actor", actor),
                          episode, end, terminal=rng.random(n) < 0.1)


def filled_tables(sampler: str) -> dict:
    rng = np.random.default_rng(0)
    d1 = D1Table(40, frame_shape=SMALL, sampler=sampler)
    d1.add(segment(rng, "a", 0, 0, 12, True))  # ended
    d1.add(segment(rng, "b", 0, 0, 9, False))
    d1.add(segment(rng, "a", 1, 0, 15, False))
    d1.add(segment(rng, "b", 0, 9, 10, False))  # the ring wrapped; two stay open
    d2 = D2Table(10, stack_shape=SMALL_SHAPES.state, sampler=sampler)
    for n in (6, 7):
        d2.add(transitions(rng, n, SMALL_SHAPES))
    if sampler == "prioritized":
        for table in (d1, d2):
            batch = table.sample(8, rng)
            table.update_priorities(batch.indices, rng.uniform(0, 5, 8))
    return {"d1": d1, "d2": d2}


def assert_same(first, second) -> None:
    a, b = first.state_dict(), second.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


@pytest.mark.parametrize("sampler", ["uniform", "prioritized"])
def test_a_snapshot_restores_the_same_contents_and_behaviour(tmp_path, sampler):
    tables = filled_tables(sampler)
    path = tmp_path / "replay.npz"
    save_snapshot(path, tables, {"inserts": {"d1": 46}, "note": "after 46 steps"})
    restored, extra = load_snapshot(path)
    assert extra == {"inserts": {"d1": 46}, "note": "after 46 steps"}
    assert set(restored) == {"d1", "d2"}
    for name, table in tables.items():
        assert_same(table, restored[name])
        assert len(restored[name]) == len(table)
        first = table.sample(64, np.random.default_rng(9))
        second = restored[name].sample(64, np.random.default_rng(9))
        for key, value in vars(first).items():
            assert np.array_equal(value, getattr(second, key)), (name, key)
    # Open episodes go on where they were, in the original and in the restored table alike.
    rng = np.random.default_rng(4)
    follow_up = segment(rng, "b", 0, 19, 5, True)
    for table in (tables["d1"], restored["d1"]):
        table.add(follow_up)
    assert_same(tables["d1"], restored["d1"])
    with pytest.raises(ValueError, match="already ended"):
        restored["d1"].add(segment(rng, "a", 0, 0, 2, False))


def test_saving_keeps_the_old_snapshot_as_the_previous_one_and_no_temporary_file(tmp_path):
    path = tmp_path / "replay.npz"
    empty = {"d1": D1Table(8, frame_shape=SMALL)}
    save_snapshot(path, empty, {"round": 1})
    save_snapshot(path, filled_tables("uniform"), {"round": 2})
    kept = ["replay.npz", "replay.prev.npz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == kept
    assert load_snapshot(path)[1] == {"round": 2}
    assert load_snapshot(previous_path(path))[1] == {"round": 1}
    with pytest.raises(ValueError, match="JSON"):
        save_snapshot(path, empty, {"bad": object()})
    assert sorted(p.name for p in tmp_path.iterdir()) == kept
    assert load_snapshot(path)[1] == {"round": 2}  # the failed save left both whole
    assert load_snapshot(previous_path(path))[1] == {"round": 1}


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def damaged(tmp_path, how: str):
    """A good snapshot, then broken in one way."""
    path = tmp_path / "replay.npz"
    save_snapshot(path, filled_tables("uniform"), {})
    data = bytearray(path.read_bytes())
    if how == "truncated":
        path.write_bytes(bytes(data[: len(data) // 2]))
        return path
    if how == "flipped byte":
        data[len(data) // 3] ^= 0xFF
        path.write_bytes(bytes(data))
        return path
    if how == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(5000))
        return path
    if how == "plain npy":
        path.write_bytes(npy_bytes(np.zeros(3)))
        return path
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    manifest = json.loads(np.load(path)["manifest"].tobytes())
    if how == "pickled array":
        members["d1/frames.npy"] = npy_bytes(np.array([{"x": 1}], dtype=object))
    elif how == "other version":
        manifest["version"] = 99
    elif how == "mismatched shape":
        manifest["tables"]["d1"]["scalars"]["capacity"] = 41
    elif how == "missing array":
        del members["d1/prev.npy"]
    members["manifest.npy"] = npy_bytes(np.frombuffer(json.dumps(manifest).encode(), np.uint8))
    with zipfile.ZipFile(path, "w") as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)
    return path


@pytest.mark.parametrize("how", ["truncated", "flipped byte", "garbage", "plain npy",
                                 "pickled array", "other version", "mismatched shape",
                                 "missing array"])
def test_a_damaged_snapshot_is_refused_with_a_clear_error(tmp_path, how):
    path = damaged(tmp_path, how)
    with pytest.raises(ValueError, match="cannot be restored"):
        load_snapshot(path)


def test_a_missing_snapshot_is_not_an_error_of_format(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_snapshot(tmp_path / "none.npz")
