"""The replay server's core without Zenoh: records in, batches or reasons out, counted."""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np
import pytest

from hdqn.common.config import load_config
from hdqn.common.transport.codec import WireError
from hdqn.common.transport.messages import (
    NotReady,
    PriorityUpdate,
    SampleReply,
    SampleRequest,
    Sender,
)
from hdqn.replay_server.service import IngestQueue, ReplayService
from tests.conftest import ACTOR, MONTEZUMA, segment, transitions, wait_until

LEARNER = Sender("default", "learner", "0")
LOG = logging.getLogger("test")


def service(tmp_path, *overrides: str) -> ReplayService:
    config = load_config(None, [f"run.run_dir={tmp_path}", "replay.d1_min_size=20",
                                "replay.d2_min_size=2", "replay.error_buffer=64",
                                "learner.batch_size=8", *overrides], "test")
    return ReplayService(config, MONTEZUMA, Sender("default", "replay", "0"), LOG)


def episode(rng, steps: int, sender: Sender = ACTOR, number: int = 1, size: int = 10) -> list:
    """One episode's segments, `size` steps each."""
    return [segment(rng, min(size, steps - start), start, sender=sender, episode=number,
                    episode_end=start + size >= steps) for start in range(0, steps, size)]


def test_d1_is_not_ready_until_its_minimum_then_samples_and_counts_the_experience(tmp_path):
    rng = np.random.default_rng(0)
    replay = service(tmp_path)
    request = SampleRequest(LEARNER, "d1", 8, 1)
    early = replay.sample(request)
    assert isinstance(early, NotReady) and "holds 0 of the 20" in early.reason
    for part in episode(rng, 30):
        replay.insert(part)
    answer = replay.sample(request)
    assert isinstance(answer, SampleReply) and len(answer.batch) == 8
    assert answer.progress == replay.progress and answer.progress.env_steps == 30
    assert replay.status()["actors"] == {}  # only actors seen alive are listed
    replay.member("actor", ACTOR.id, True)
    assert replay.status()["actors"] == {ACTOR.id: 30}


def test_a_segment_that_breaks_the_episode_is_rejected_counted_and_changes_nothing(tmp_path):
    rng = np.random.default_rng(1)
    replay = service(tmp_path)
    first, second = episode(rng, 20)
    replay.insert(first)
    replay.insert(dataclasses.replace(second, first_step=12))  # steps 10, 11 missing
    assert replay.status()["rejected"] == {"d1.inconsistent": 1}
    assert replay.env_steps == 10
    replay.insert(second)
    assert replay.env_steps == 20 and replay.status()["rejected_total"] == 1


def test_d2_allows_the_same_samples_per_env_step_as_d1_and_status_measures_it(tmp_path):
    rng = np.random.default_rng(2)
    replay = service(tmp_path, "learner.updates_per_env_step=0.25")  # 2 samples a step
    counts = {"d1": 0, "d2": 0}
    for option in range(40):
        replay.insert(transitions(rng, 1, steps=np.array([50], np.int32)))
        replay.insert(episode(rng, 50, number=option, size=50)[0])
        for table in ("d1", "d2"):
            while isinstance(replay.sample(SampleRequest(LEARNER, table, 8, 0)), SampleReply):
                counts[table] += 8
    assert abs(counts["d1"] - counts["d2"]) <= 2 * 50 + 8
    status = replay.status()
    for table in ("d1", "d2"):
        assert status[table]["configured_samples_per_env_step"] == 2.0
        assert 1.9 <= status[table]["samples_per_env_step"] <= 2.0 + (64 + 8) / 1_900
    assert status["pacing"] == "cadence"


def test_priority_updates_of_a_uniform_table_are_rejected_and_counted(tmp_path):
    replay = service(tmp_path)
    replay.insert(PriorityUpdate(LEARNER, "d1", np.array([0], np.int64),
                                 np.array([1.0], np.float32)))
    assert replay.status()["rejected"] == {"priorities.inconsistent": 1}


def test_too_large_requests_and_other_runs_are_refused(tmp_path):
    replay = service(tmp_path)
    with pytest.raises(WireError) as caught:
        replay.sample(SampleRequest(LEARNER, "d1", 4096, 1))
    assert caught.value.reason == "too_large"
    with pytest.raises(WireError) as caught:
        replay.check_run(Sender("elsewhere", "actor", "a0"))
    assert caught.value.reason == "wrong_run"


def test_a_snapshot_restores_tables_and_limiters_under_a_new_incarnation(tmp_path):
    rng = np.random.default_rng(3)
    replay = service(tmp_path)
    for part in episode(rng, 40):
        replay.insert(part)
    replay.insert(transitions(rng, 3))
    while isinstance(replay.sample(SampleRequest(LEARNER, "d1", 8, 0)), SampleReply):
        pass
    replay.snapshot()
    restored = service(tmp_path)
    for name in ("d1", "d2"):
        assert len(restored.tables[name].storage) == len(replay.tables[name].storage)
        assert restored.tables[name].limiter.state() == replay.tables[name].limiter.state()
    assert restored.incarnation != replay.incarnation and restored.env_steps == 0
    assert isinstance(restored.sample(SampleRequest(LEARNER, "d1", 8, 0)), NotReady)


def test_members_are_bounded(tmp_path):
    replay = service(tmp_path, "replay.max_actors=2")
    for number in range(10):
        replay.member("actor", f"a{number}", True)
    assert replay.status()["alive"] == {"actor": 4}
    replay.member("actor", "a0", False)
    assert replay.status()["alive"] == {"actor": 3}


def test_the_ingest_queue_is_bounded_in_items_and_bytes_and_waits_for_room():
    queue = IngestQueue(max_items=2, max_bytes=100)
    assert queue.put("a", 60, timeout=0) and not queue.put("b", 60, timeout=0.01)
    assert queue.put("b", 40, timeout=0) and not queue.put("c", 1, timeout=0.01)
    assert queue.waits == 2
    put: list[bool] = []
    waiting = threading.Thread(target=lambda: put.append(queue.put("c", 1, timeout=60.0)))
    waiting.start()
    wait_until(lambda: queue.waits == 3, 30, "the put finding the queue full")
    assert waiting.is_alive() and put == []  # waiting for room
    assert queue.get(1.0) == "a"
    waiting.join(30)
    assert put == [True], "the waiting put did not take the room the get made"
    assert [queue.get(0.1), queue.get(0.1), queue.get(0.01)] == ["b", "c", None]
    big = IngestQueue(max_items=4, max_bytes=10)
    assert big.put("huge", 1_000, timeout=0)  # one oversized item gets through when empty
