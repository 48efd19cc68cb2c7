"""Tables a same-host learner maps: what it gathers is bit for bit what the server samples.

The in-process part drives real tables placed in real table files and a learner-side mapping
of them, the answer between them through the codec; the live part runs `hdqn router` and
`hdqn replay` processes and a learner's fetchers on a real Zenoh session: kill -9 and restart
while mapped, the size bound, the files' permissions, and the fallback to whole frames.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import signal
import stat
import subprocess
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest
import torch

from hdqn.common.config import load_config
from hdqn.common.harness.synthetic_messages import MONTEZUMA, REPLAY, segment, transitions
from hdqn.common.runtime import process_logger
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    ReplayProgress,
    SampleReply,
    SampleRequest,
    Sender,
    Shapes,
    SharedSampleReply,
)
from hdqn.common.transport.session import (
    ZenohSettings,
    declare_data_publisher,
    open_session,
    wait_for_subscribers,
)
from hdqn.common.transport.shared_tables import (
    SHM_DIRECTORY,
    Unmappable,
    create_table_file,
    file_name,
    map_table_file,
)
from hdqn.learner.dqn import to_device
from hdqn.learner.fetcher import Fetcher, FrameBuffers, SharedTables
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from hdqn.replay_server.service import ReplayService
from tests.conftest import wait_until
from tests.test_cli_failures import namespaces_work
from tests.test_replay_server import HDQN, START_TIMEOUT_S, stop_process
from tests.test_replay_server import router as router  # the module's router fixture

# One router for the module's live tests, on one xdist worker (make test: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("shared-tables")
SMALL = Shapes(frame=(6, 5), stack=4, n_actions=18, n_goals=6)
SMALL_LIMITS = codec.WireLimits(SMALL)
RUN = "shared"
TOKEN = 0x1234_5678_9ABC_DEF0


def answer(table: str, shared, drawn) -> SharedSampleReply:
    """The server's answer of one draw (refs, items, frame counts of its batches) as the
    learner receives it: encoded and decoded by the codec."""
    refs, items, counts = drawn
    reply = SharedSampleReply(REPLAY, 7, ReplayProgress(1, 2), table, shared.name, TOKEN, refs,
                              items, counts)
    return codec.decode(codec.encode(reply, SMALL_LIMITS), SMALL_LIMITS, SharedSampleReply)


def gathered(learner: SharedTables, reply: SharedSampleReply) -> list:
    return list(learner.gather(reply))


class Actors:
    """Interleaved episodes of three actors, of random lengths: stacks start inside them."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.state = {actor: [0, 0] for actor in ("a0", "a1", "a2")}  # episode, next step
        self.sent = 0

    def fill(self, table: D1Table, segments: int) -> None:
        rng, state = self.rng, self.state
        for _ in range(segments):
            self.sent += 1
            actor = ("a0", "a1", "a2")[self.sent % 3]
            episode, step = state[actor]
            n = int(rng.integers(1, 7))
            end = bool(rng.random() < 0.3)
            table.add(segment(rng, n, step, SMALL, Sender(RUN, "actor", actor), episode, end))
            state[actor] = [episode + 1, 0] if end else [episode, step + n]


def assert_same_batch(got, expected) -> None:
    for name in ("frames", "state", "next_state", "action", "goal", "intrinsic", "extrinsic",
                 "goal_reached", "terminal", "horizon", "window_return", "window_terminal",
                 "indices", "weights", "start_state", "end_state",
                 "extrinsic_return", "steps", "next_goals"):
        if hasattr(expected, name):
            mine, theirs = getattr(got, name), getattr(expected, name)
            assert mine.dtype == theirs.dtype and mine.shape == theirs.shape, name
            assert mine.tobytes() == theirs.tobytes(), name


@pytest.mark.parametrize(("sampler", "n_step"), [("uniform", 1), ("prioritized", 1),
                                                 ("uniform", 3)])
def test_gathered_d1_stacks_are_bit_for_bit_the_servers_own_sample(tmp_path, sampler, n_step):
    """Also for n-step windows, whose batches have more distinct frames (the stack at each
    window's end), which the learner's buffers must hold."""
    rng = np.random.default_rng(3)
    capacity = 97
    table = D1Table(capacity, SMALL.frame, SMALL.stack, sampler=sampler, n_step=n_step,
                    gamma=0.9)
    actors = Actors(rng)
    actors.fill(table, 20)  # stored before the table moves into its file (a restore)
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d1"), TOKEN, "d1", SMALL,
                               capacity)
    table.place(shared.arrays)
    learner = SharedTables(tmp_path, RUN, SMALL)
    repeated_first_frame = 0
    weights = set()
    for round_index in range(12):
        actors.fill(table, 15)
        if sampler == "prioritized":
            probe = table.sample(16, rng)
            table.update_priorities(probe.indices, rng.random(16).astype(np.float32) * 5)
        twin = copy.deepcopy(table)  # the same draws, from the table's own arrays
        twin_rng, rng_here = (np.random.default_rng(round_index) for _ in range(2))
        expected = [twin.sample(64, twin_rng) for _ in range(3)]
        reply = answer("d1", shared, table.sample_refs(64, rng_here, count=3))
        for got, wanted in zip(gathered(learner, reply), expected, strict=True):
            assert got is not None
            assert_same_batch(got, wanted)
            assert np.array_equal(got.frames[got.state], wanted.frames[wanted.state])
            repeated_first_frame += int((got.state[:, 0] == got.state[:, 1]).sum())
            weights.update(got.weights.tolist())
    assert table._written > 3 * capacity, "the ring must wrap"
    assert learner.buffers.allocated <= 4, "36 batches gathered into the buffers of 4"
    assert repeated_first_frame, "some stacks must start inside their episode"
    assert len(weights) > 1 if sampler == "prioritized" else weights == {1.0}


def test_long_windows_with_more_frames_than_one_step_needs_decode_and_gather(tmp_path):
    """Long episodes in a big table: most sampled 5-step windows end in a stack of their own,
    so a batch has more distinct frames than stack + 1 per item. The learner sizes its
    buffers from the answer (the server's n_step decides), and the codec admits them."""
    rng = np.random.default_rng(6)
    capacity = 4000
    table = D1Table(capacity, SMALL.frame, SMALL.stack, n_step=5, gamma=0.9)
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d1"), TOKEN, "d1", SMALL,
                               capacity)
    table.place(shared.arrays)
    for index in range(100):
        table.add(segment(rng, 30, 30 * index, SMALL, Sender(RUN, "actor", "a0"), 0, False))
    expected = copy.deepcopy(table).sample(64, np.random.default_rng(1))
    reply = answer("d1", shared, table.sample_refs(64, np.random.default_rng(1)))
    assert int(reply.frame_counts.max()) > (SMALL.stack + 1) * 64
    [got] = gathered(SharedTables(tmp_path, RUN, SMALL), reply)
    assert got is not None and got.horizon.max() == 5
    assert_same_batch(got, expected)


def test_gathered_d2_stacks_are_bit_for_bit_the_servers_own_sample(tmp_path):
    rng = np.random.default_rng(4)
    capacity = 23
    table = D2Table(capacity, SMALL.state, SMALL.n_goals, sampler="prioritized")
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d2"), TOKEN, "d2", SMALL,
                               capacity)
    table.place(shared.arrays)
    learner = SharedTables(tmp_path, RUN, SMALL)
    for round_index in range(6):
        table.add(transitions(rng, 9, SMALL))
        probe = table.sample(8, rng)
        table.update_priorities(probe.indices, rng.random(8).astype(np.float32))
        twin_rng, rng_here = (np.random.default_rng(round_index) for _ in range(2))
        twin = copy.deepcopy(table)
        expected = [twin.sample(16, twin_rng) for _ in range(2)]
        reply = answer("d2", shared, table.sample_refs(16, rng_here, count=2))
        for got, wanted in zip(gathered(learner, reply), expected, strict=True):
            assert_same_batch(got, wanted)


def test_a_batch_overtaken_by_the_writer_is_dropped_alone(tmp_path):
    """The ring moving on over an answer's slots drops the batches it overtook, and only
    those: a slot the writer is rewriting drops the one batch that has it."""
    rng = np.random.default_rng(5)
    capacity = 40
    table = D1Table(capacity, SMALL.frame, SMALL.stack)
    actors = Actors(rng)
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d1"), TOKEN, "d1", SMALL,
                               capacity)
    table.place(shared.arrays)
    learner = SharedTables(tmp_path, RUN, SMALL)
    actors.fill(table, 12)
    drawn = table.sample_refs(32, rng)
    reply = answer("d1", shared, drawn)
    assert gathered(learner, reply)[0] is not None
    actors.fill(table, 6)  # the answer was issued; then the ring moves on over some slots
    overwritten = shared.arrays["generation"][drawn[0].slots] != drawn[0].generations
    assert overwritten.any() and gathered(learner, reply) == [None]

    refs, items, counts = table.sample_refs(4, rng, count=3)
    ends = np.cumsum(counts)
    own = [set(refs.slots[end - n:end].tolist()) for end, n in zip(ends, counts, strict=True)]
    only_second = sorted(own[1] - own[0] - own[2])
    assert only_second, "batch 1 needs a slot of its own"
    shared.arrays["generation"][only_second[0]] = -1  # the writer starts rewriting it
    first, second, third = gathered(learner, answer("d1", shared, (refs, items, counts)))
    assert first is not None and second is None and third is not None


@pytest.mark.parametrize("table_kind", ["d1", "d2"])
def test_a_batch_gathered_fewer_writes_after_its_draw_than_the_margin_is_intact(tmp_path,
                                                                            table_kind):
    """The ring's next `margin` writes are never drawn: an answer gathered that many writes
    late is whole, where without the margin most such answers race the writer."""
    rng = np.random.default_rng(6)
    capacity, margin, late = 200, 40, 36  # a write is a frame (d1) or an item (d2)

    def table_for(margin_writes: int):
        if table_kind == "d1":
            table = D1Table(capacity, SMALL.frame, SMALL.stack)
            actors = Actors(rng)

            def write(n: int) -> None:
                target = table._written + n
                while table._written < target - 6:  # a segment writes at most 7 frames
                    actors.fill(table, 1)
        else:
            table = D2Table(capacity, SMALL.state, SMALL.n_goals)

            def write(n: int) -> None:
                for _ in range(n // capacity):
                    table.add(transitions(rng, capacity, SMALL))
                table.add(transitions(rng, n % capacity, SMALL))
        shared = create_table_file(tmp_path, file_name(RUN, str(margin_writes), TOKEN,
                                                       table_kind), TOKEN, table_kind, SMALL,
                                   capacity)
        table.place(shared.arrays)
        write(3 * capacity)  # wrapped
        return table, shared, write

    for margin_writes, raced_at_most, raced_at_least in ((margin, 0, 0), (0, 60, 20)):
        table, shared, write = table_for(margin_writes)
        learner = SharedTables(tmp_path, RUN, SMALL)
        raced = 0
        for _ in range(60):
            reply = answer(table_kind, shared, table.sample_refs(16, rng, 1, margin_writes))
            write(late)  # the learner gathers this late
            raced += sum(batch is None for batch in gathered(learner, reply))
        assert raced_at_least <= raced <= raced_at_most, (margin_writes, raced)


def test_an_answers_batches_are_gathered_one_at_a_time_into_one_reused_buffer(tmp_path):
    """A fetcher done with each batch before it takes the next (it queues it) gathers a whole
    answer into one buffer, the one still in the cache."""
    rng = np.random.default_rng(7)
    table = D1Table(97, SMALL.frame, SMALL.stack)
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d1"), TOKEN, "d1", SMALL,
                               97)
    table.place(shared.arrays)
    Actors(rng).fill(table, 40)
    learner = SharedTables(tmp_path, RUN, SMALL)
    addresses = set()
    for batch in learner.gather(answer("d1", shared, table.sample_refs(16, rng, count=8))):
        addresses.add(batch.frames.ctypes.data)
        del batch
    assert learner.buffers.allocated == 1 and len(addresses) == 1


def test_a_frame_buffer_is_reused_only_once_nothing_uses_its_batch():
    buffers = FrameBuffers(None)
    shape = (8, *SMALL.frame)
    first = buffers.lease(shape)
    first[:] = 1
    held = torch.from_numpy(first[2:5])  # the update's tensor of a batch's frames
    del first
    second = buffers.lease(shape)
    second[:] = 2
    assert bool((held == 1).all()) and buffers.allocated == 2
    del second
    for _ in range(20):  # batches gathered and dropped, one after another
        buffers.lease(shape)[:] = 3
    assert bool((held == 1).all()) and buffers.allocated == 2
    del held
    both = buffers.lease(shape), buffers.lease(shape)
    assert buffers.allocated == 2 and both[0].ctypes.data != both[1].ctypes.data


def test_only_this_runs_own_file_written_by_this_user_alone_is_mapped(tmp_path):
    shared = create_table_file(tmp_path, file_name(RUN, "0", TOKEN, "d1"), TOKEN, "d1", SMALL,
                               40)
    info = shared.path.lstat()
    assert stat.S_IMODE(info.st_mode) == 0o600 and info.st_uid == os.getuid()
    assert map_table_file(tmp_path, shared.name, TOKEN, RUN, "d1", SMALL)["frames"].shape \
        == (40, *SMALL.frame)
    refused = {
        "another run": (shared.name, TOKEN, "other", "d1"),
        "another token": (shared.name, TOKEN + 1, RUN, "d1"),
        "another table": (shared.name, TOKEN, RUN, "d2"),
        "a path": (f"../{shared.name}", TOKEN, RUN, "d1"),
    }
    for what, (name, token, run, table) in refused.items():
        with pytest.raises(Unmappable):
            map_table_file(tmp_path, name, token, run, table, SMALL)
        assert what
    link = tmp_path / file_name(RUN, "1", TOKEN, "d1")
    link.symlink_to(shared.path)
    with pytest.raises(Unmappable):
        map_table_file(tmp_path, link.name, TOKEN, RUN, "d1", SMALL)
    os.chmod(shared.path, 0o620)  # a group that may write it
    with pytest.raises(Unmappable, match="only it can write"):
        map_table_file(tmp_path, shared.name, TOKEN, RUN, "d1", SMALL)
    os.chmod(shared.path, 0o600)
    view = map_table_file(tmp_path, shared.name, TOKEN, RUN, "d1", SMALL)["frames"]
    assert not view.flags.writeable
    shared.remove()
    assert not shared.path.exists()


# ---------------------------------------------------------------------------------------------
# live: real processes

D1_CAPACITY = 400
EXIT_TIMEOUT_S = 90.0  # a refused start under load: it returns as soon as the process ends


def table_files(run: str) -> list[Path]:
    return sorted(SHM_DIRECTORY.glob(f"hdqn+{run}+0+*"))


def replay_command(router_endpoint: str, run: str, run_dir: Path, *overrides: str,
                   ) -> list[str]:
    command = [HDQN, "replay", "--connect", router_endpoint, "--run", run, "--profile", "test",
               "--set", f"run.run_dir={run_dir}", "--set", f"replay.d1_capacity={D1_CAPACITY}",
               "--set", "replay.d2_capacity=16", "--set", "replay.d2_min_size=1",
               "--set", "replay.d1_min_size=1",
               "--set", "replay.pacing=off", "--set", "replay.snapshot_interval_s=0"]
    for item in overrides:
        command += ["--set", item]
    return command


def start_replay(router_endpoint: str, run: str, run_dir: Path, *overrides: str,
                 ) -> subprocess.Popen:
    log = open(run_dir / f"replay.{uuid.uuid4().hex[:6]}.log", "wb")  # noqa: SIM115
    return subprocess.Popen(replay_command(router_endpoint, run, run_dir, *overrides),
                            stdout=log, stderr=subprocess.STDOUT)


def publish_episode(session, keys: Keys, rng: np.random.Generator, episode: int) -> None:
    publisher = declare_data_publisher(session, keys.d1("a0"))
    try:
        assert wait_for_subscribers(publisher, 10), "no replay subscriber"
        publisher.put(codec.encode(segment(rng, 60, 0, MONTEZUMA, Sender(keys.run, "actor", "a0"),
                                           episode, True)))
    finally:
        publisher.undeclare()


def fetcher(session, keys: Keys, shared: SharedTables, stop: threading.Event,
            move=None) -> Fetcher:
    return Fetcher(session, keys, Sender(keys.run, "learner", "0"), "d1", 32, 2,
                   codec.WireLimits(MONTEZUMA), stop, process_logger("learner", "test"),
                   lambda server, progress: None, shared=shared, move=move)


def to_tensor(batch):
    """What DeviceMover does for CUDA, on the CPU: the frames become the update's tensor."""
    return dataclasses.replace(batch, frames=torch.from_numpy(batch.frames))


def test_a_learner_keeps_sampling_across_kill_9_and_restart_and_nothing_is_left(router,
                                                                                 tmp_path):
    run = f"s{uuid.uuid4().hex[:10]}"
    keys = Keys(run)
    rng = np.random.default_rng(6)
    stop = threading.Event()
    server = start_replay(router, run, tmp_path)
    with open_session(ZenohSettings(run=run, connect=(router,))) as session:
        try:
            files = wait_until(lambda: len(table_files(run)) == 2 and table_files(run),
                               START_TIMEOUT_S, "the replay server's table files")
            for path in files:  # the server's user alone may read or write them
                info = path.lstat()
                assert stat.S_IMODE(info.st_mode) == 0o600 and info.st_uid == os.getuid()
                assert f"+{server.pid}+" in path.name
            publish_episode(session, keys, rng, 0)
            same_host = SharedTables(SHM_DIRECTORY, run, MONTEZUMA)
            elsewhere = SharedTables(tmp_path, run, MONTEZUMA)  # the files are not there
            mapped, remote = fetcher(session, keys, same_host, stop, to_tensor), \
                fetcher(session, keys, elsewhere, stop)
            # Nobody takes a batch: each fetcher gathers (and moves) ahead until its queue is
            # full, as it does while the learner updates on the batch before.
            wait_until(lambda: mapped.batches.full() and mapped.gathered >= 2, 20,
                       "batches gathered from the shared table ahead of the update")
            batch = mapped.take()
            assert isinstance(batch.frames, torch.Tensor) and len(batch) == 32
            assert to_device(batch.frames, torch.device("cpu")) is batch.frames
            assert batch.frames.shape[1:] == MONTEZUMA.frame
            wait_until(lambda: remote.fell_back and remote.batches.full(), 20,
                       "the learner without the files to fall back to whole frames")
            assert remote.gathered == 0 and remote.host == ""

            server.send_signal(signal.SIGKILL)
            server.wait(10)
            assert table_files(run) == files, "kill -9 leaves the files to the next start"
            server = start_replay(router, run, tmp_path)
            wait_until(lambda: (now := table_files(run)) and len(now) == 2
                       and not set(now) & set(files), START_TIMEOUT_S,
                       "the next start to reclaim them and make its own")
            publish_episode(session, keys, rng, 1)
            before = mapped.gathered

            def updating() -> bool:  # the learner takes every batch, old server's or new
                while mapped.take() is not None:
                    pass
                return same_host.remaps == 2 and mapped.gathered > before + 1

            wait_until(updating, 30,
                       "the learner to map the restarted server's table and gather from it")
            assert all(thread.is_alive() for thread in mapped.threads)
            assert not mapped.fell_back
        finally:
            stop.set()
            code = stop_process(server)
    assert code == 0
    assert table_files(run) == [], "a stopped server removes its table files"


def test_tables_that_do_not_fit_are_one_line_naming_the_key(router, tmp_path):
    """Beyond replay.shared_tables_max_mib, or beyond a directory's free space (a 1 MiB tmpfs
    in the command's own mount namespace, where about 4 MiB are needed): exit 2, one line."""
    run = f"s{uuid.uuid4().hex[:10]}"
    bounded = start_replay(router, run, tmp_path, "replay.shared_tables=shm",
                           "replay.shared_tables_max_mib=1")
    small_dir = tmp_path / "small"
    tables = small_dir / "replay" / "tables"
    tables.mkdir(parents=True)
    small = None
    if namespaces_work():
        mount = f"mount -t tmpfs -o size=1m tmpfs {tables} && exec \"$@\""
        with open(small_dir / "replay.log", "wb") as out:
            small = subprocess.Popen(
                ["unshare", "-rm", "sh", "-c", mount, "sh",
                 *replay_command(router, run, small_dir, "replay.shared_tables=run_dir")],
                stdout=out, stderr=subprocess.STDOUT)
    logs = {"replay.shared_tables_max_mib: the tables need": next(tmp_path.glob("replay.*.log"))}
    assert bounded.wait(EXIT_TIMEOUT_S) == 2
    if small is not None:
        assert small.wait(EXIT_TIMEOUT_S) == 2
        logs["MiB free"] = small_dir / "replay.log"
    for expected, log in logs.items():
        text = log.read_text()
        assert "Traceback" not in text and expected in text.strip().splitlines()[-1], text
    assert table_files(run) == [] and not list(tables.iterdir())
    if small is None:
        pytest.skip("the full directory needs a mount namespace of its own (unshare -rm)")


def test_a_remote_learners_request_gets_whole_frames(tmp_path):
    """The service answers frames to a request from another host (or none named)."""
    config = load_config(overrides=[f"run.run_dir={tmp_path}", f"run.name={RUN}",
                                    "replay.d1_capacity=64", "replay.d2_capacity=16",
                                    "replay.d1_min_size=1", "replay.d2_min_size=1",
                                    "replay.pacing=off"])
    service = ReplayService(config, SMALL, REPLAY, process_logger("replay", "test"))
    rng = np.random.default_rng(7)
    service.insert(segment(rng, 30, 0, SMALL, Sender(RUN, "actor", "a0")))
    learner = Sender(RUN, "learner", "0")
    here = service.sample(SampleRequest(learner, "d1", 8, 1, service.host, count=4))
    there = service.sample(SampleRequest(learner, "d1", 8, 2, "another-host", count=4))
    nowhere = service.sample(SampleRequest(learner, "d1", 8, 3))
    assert isinstance(here, SharedSampleReply) and here.file == service.shared_files["d1"].name
    assert len(here.frame_counts) == 4 and service.tables["d1"].sampled == 4 * 8 + 2 * 8
    assert isinstance(there, SampleReply) and isinstance(nowhere, SampleReply)
    service.release_tables()
    assert not service.shared_files["d1"].path.exists()


@pytest.mark.parametrize("margin", [0.0, 0.25])
def test_same_host_answers_name_no_frame_among_the_next_margin_writes(tmp_path, margin):
    config = load_config(overrides=[f"run.run_dir={tmp_path}", f"run.name={RUN}",
                                    "replay.d1_capacity=64", "replay.d2_capacity=16",
                                    "replay.d1_min_size=1", "replay.d2_min_size=1",
                                    "replay.pacing=off",
                                    f"replay.shared_tables_margin={margin}"])
    service = ReplayService(config, SMALL, REPLAY, process_logger("replay", "test"))
    rng = np.random.default_rng(8)
    for number in range(5):  # 155 frames: the ring of 64 wraps
        service.insert(segment(rng, 30, 0, SMALL, Sender(RUN, "actor", "a0"), number, True))
    floor = 5 * 31 - 64 + 16  # the write count of the first frame the next 16 writes spare
    learner = Sender(RUN, "learner", "0")
    lowest = min(int(service.sample(SampleRequest(learner, "d1", 8, i, service.host, count=8))
                     .refs.generations.min()) for i in range(20))
    service.release_tables()
    assert (lowest >= floor) == (margin > 0), (lowest, floor)
