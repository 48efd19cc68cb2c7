"""The replay server end to end: real `hdqn router` and `hdqn replay` processes, real Zenoh on
loopback, data sent the way actors send it and read back the way the learner reads it."""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdqn.common.config import Config, ConfigError, set_value
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    D1Segment,
    D2Transitions,
    NotReady,
    PriorityUpdate,
    SampleReply,
    SampleRequest,
    Sender,
    Status,
    stacks,
)
from hdqn.common.transport.session import (
    ZenohSettings,
    add_zenoh_arguments,
    declare_data_publisher,
    declare_liveliness,
    listening_locators,
    open_session,
    session_config,
    wait_for_subscribers,
    zenoh_settings,
)
from tests.conftest import LIMITS, dies_with_parent, reported_port, wait_until

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("replay-server")

HDQN = str(Path(sys.executable).with_name("hdqn"))
FRAME = (84, 84)
START_TIMEOUT_S = 30.0


def stop_process(process: subprocess.Popen, sig: int = signal.SIGTERM,
                 timeout: float = 20.0) -> int:
    """Signal a process we started and wait for it; kill it if it hangs (and fail)."""
    if process.poll() is None:
        process.send_signal(sig)
    try:
        return process.wait(timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)
        raise AssertionError(f"process {process.args[:2]} did not exit within {timeout} s") \
            from None


@pytest.fixture(scope="module")
def router(tmp_path_factory) -> Iterator[str]:
    folder = tmp_path_factory.mktemp("router")
    log = folder / "router.log"
    with open(log, "wb") as out:  # any free port; it writes the one it got once listening
        process = subprocess.Popen([HDQN, "router", "--listen", "tcp/127.0.0.1:0",
                                    "--port-file", str(folder / "router.port")],
                                   stdout=out, stderr=subprocess.STDOUT)
    try:
        port = reported_port(folder / "router.port", process, START_TIMEOUT_S)
        yield f"tcp/127.0.0.1:{port}"
    finally:
        assert stop_process(process) == 0, log.read_text()


@pytest.fixture(scope="module")
def session(router) -> Iterator[zenoh.Session]:
    with open_session(ZenohSettings(run="tests", connect=(router,))) as opened:
        yield opened


@dataclass
class Server:
    """One `hdqn replay` process of a run of its own, restartable on the same run directory."""

    endpoint: str
    run_dir: Path
    overrides: list[str]
    run: str = field(default_factory=lambda: f"t{uuid.uuid4().hex[:10]}")
    process: subprocess.Popen | None = None
    starts: int = 0

    @property
    def keys(self) -> Keys:
        return Keys(self.run)

    @property
    def log(self) -> Path:
        return self.run_dir / f"replay.{self.starts}.log"

    def start(self, session: zenoh.Session) -> None:
        self.starts += 1
        command = [HDQN, "replay", "--connect", self.endpoint, "--run", self.run, "--profile",
                   "test", "--set", f"run.run_dir={self.run_dir}"]
        for item in self.overrides:
            command += ["--set", item]
        with open(self.log, "wb") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT,
                                            preexec_fn=dies_with_parent)

        def answering() -> bool:
            assert self.process.poll() is None, self.log.read_text()
            return self.status(session, timeout=0.5) is not None

        try:
            wait_until(answering, START_TIMEOUT_S, "the replay server to answer status")
        except BaseException:
            self.stop()
            raise

    def stop(self, sig: int = signal.SIGTERM) -> int:
        code = stop_process(self.process, sig)
        self.process = None
        return code

    def status(self, session: zenoh.Session, timeout: float = 5.0) -> dict | None:
        for reply in session.get(self.keys.status("replay", "0"), timeout=timeout):
            if reply.ok is not None:
                return codec.decode(reply.ok.payload.to_bytes(), expected=Status).counters
        return None


def start_server(endpoint: str, run_dir: Path, session: zenoh.Session,
                 overrides: list[str]) -> Server:
    server = Server(endpoint, run_dir, overrides)
    server.start(session)
    return server


def request_samples(session: zenoh.Session, keys: Keys, table: str, sizes: list[int]
                    ) -> list[SampleReply | NotReady]:
    """Several sample queries in flight at once; replies matched back by request id."""
    pending = {request_id: session.get(keys.sample, timeout=20, payload=codec.encode(
        SampleRequest(learner(keys), table, size, request_id)))
        for request_id, size in enumerate(sizes)}
    answers = []
    for request_id, handler in pending.items():
        replies = [reply for reply in handler]
        assert len(replies) == 1, f"request {request_id}: {len(replies)} replies"
        assert replies[0].ok is not None, replies[0].err.payload.to_string()
        answer = codec.decode(replies[0].ok.payload.to_bytes(), LIMITS)
        assert answer.request_id == request_id and answer.table == table
        answers.append(answer)
    return answers


def learner(keys: Keys) -> Sender:
    return Sender(keys.run, "learner", "0")


# ---------------------------------------------------------------------------------------------
# what the test sends, and what the server must therefore hold


def tagged_frame(rng: np.random.Generator, uid: int) -> np.ndarray:
    """A random frame whose first 8 bytes name it, so a sampled stack can be traced back."""
    frame = rng.integers(0, 256, FRAME, dtype=np.uint8)
    frame[0, :8] = np.frombuffer(np.int64(uid).tobytes(), np.uint8)
    return frame


def frame_uid(frame: np.ndarray) -> int:
    return int(np.frombuffer(frame[0, :8].tobytes(), np.int64)[0])


@dataclass
class Episode:
    actor: str
    number: int
    frames: list[np.ndarray] = field(default_factory=list)
    written: list[int] = field(default_factory=list)  # write count of each frame
    steps: dict[str, list] = field(default_factory=lambda: collections.defaultdict(list))


@dataclass
class D1Plan:
    """Segments of interleaved actors' episodes, in send order, with the expected contents."""

    segments: list[D1Segment]
    episodes: dict[tuple[str, int], Episode]
    by_uid: dict[int, tuple[str, int, int]]  # frame uid -> (actor, episode, frame index)
    capacity: int

    @property
    def frames_written(self) -> int:
        return sum(len(e.frames) for e in self.episodes.values())

    def intact(self) -> set[tuple[str, int, int]]:
        """Transitions whose every frame is still in the ring: the oldest one decides."""
        floor = self.frames_written - self.capacity
        return {(e.actor, e.number, t) for e in self.episodes.values()
                for t in range(len(e.frames) - 1) if e.written[max(t - 3, 0)] >= floor}

    def naive(self, actor: str, number: int, t: int) -> dict[str, np.ndarray]:
        episode = self.episodes[(actor, number)]
        stack = [episode.frames[max(j, 0)] for j in range(t - 4, t + 2)]
        done = episode.steps["goal_reached"][t] or episode.steps["terminal"][t]
        return {"state": np.stack(stack[1:5]), "next_state": np.stack(stack[2:6]),
                **{name: episode.steps[name][t] for name in
                   ("action", "goal", "intrinsic", "extrinsic")}, "done": done}


def plan_d1(run: str, seed: int, actors: list[str], episodes_per_actor: int,
            capacity: int) -> D1Plan:
    rng = np.random.default_rng(seed)
    pending: dict[str, list[D1Segment]] = {}
    episodes: dict[tuple[str, int], Episode] = {}
    by_uid: dict[int, tuple[str, int, int]] = {}
    for actor in actors:
        pending[actor] = []
        for number in range(10, 10 + episodes_per_actor):
            episode = episodes[(actor, number)] = Episode(actor, number)
            length = int(rng.integers(1, 40))
            ends_terminal = bool(rng.random() < 0.6)
            step = 0
            while step < length:
                n = min(int(rng.integers(1, 15)), length - step)
                new = n + (step == 0)
                frames = []
                for _ in range(new):
                    uid = len(by_uid)
                    by_uid[uid] = (actor, episode.number, len(episode.frames))
                    frames.append(tagged_frame(rng, uid))
                    episode.frames.append(frames[-1])
                last = step + n == length
                steps = {
                    "action": rng.integers(0, 18, n, dtype=np.uint8),
                    "goal": rng.integers(0, 6, n, dtype=np.uint8),
                    "intrinsic": rng.standard_normal(n).astype(np.float32),
                    "extrinsic": rng.standard_normal(n).astype(np.float32),
                    "goal_reached": rng.random(n) < 0.3,
                    "terminal": (np.arange(n) == n - 1) & last & ends_terminal,
                }
                for name, values in steps.items():
                    episode.steps[name].extend(values.tolist())
                pending[actor].append(D1Segment(
                    sender=Sender(run, "actor", actor), episode=episode.number,
                    first_step=step, frames=np.stack(frames), **steps, episode_end=last))
                step += n
    # Interleave the actors at random, each actor's segments in order.
    segments = []
    while any(pending.values()):
        actor = rng.choice([a for a, queue in pending.items() if queue])
        segments.append(pending[actor].pop(0))
    written = 0
    for segment in segments:
        episode = episodes[(segment.sender.id, segment.episode)]
        for _ in range(len(segment.frames)):
            episode.written.append(written)
            written += 1
    return D1Plan(segments, episodes, by_uid, capacity)


def plan_d2(run: str, seed: int, count: int) -> list[D2Transitions]:
    """D2 transitions in batches of 1..4, each start state tagged with its transition number."""
    rng = np.random.default_rng(seed)
    batches, sent = [], 0
    while sent < count:
        n = min(int(rng.integers(1, 5)), count - sent)
        start = np.stack([np.stack([tagged_frame(rng, sent + i)] * 4) for i in range(n)])
        next_goals = rng.random((n, 6)) < 0.5
        next_goals[:, 2] = True
        batches.append(D2Transitions(
            sender=Sender(run, "actor", f"a{sent % 2}"), start_state=start,
            goal=rng.integers(0, 6, n, dtype=np.uint8),
            extrinsic_return=rng.standard_normal(n).astype(np.float32),
            end_state=rng.integers(0, 256, (n, 4, *FRAME), dtype=np.uint8),
            terminal=rng.random(n) < 0.5, steps=rng.integers(1, 100, n, dtype=np.int32),
            next_goals=next_goals))
        sent += n
    return batches


def publish(session: zenoh.Session, keys: Keys, messages: list, table: str) -> None:
    """Publish as actors do: one RELIABLE + BLOCK publisher per actor key."""
    publishers: dict[str, zenoh.Publisher] = {}
    for message in messages:
        actor = message.sender.id
        if actor not in publishers:
            key = keys.d1(actor) if table == "d1" else keys.d2(actor)
            publishers[actor] = declare_data_publisher(session, key)
            assert wait_for_subscribers(publishers[actor], 10), "no replay subscriber"
        publishers[actor].put(codec.encode(message))
    for publisher in publishers.values():
        publisher.undeclare()


D1_CAPACITY = 300
D2_CAPACITY = 16
D2_SENT = 27


@dataclass
class Filled:
    server: Server
    d1: D1Plan
    d2: list[D2Transitions]


@pytest.fixture(scope="module")
def filled(router, session, tmp_path_factory) -> Iterator[Filled]:
    """A server with a small D1 (it wraps) and D2 (it evicts), fed by three actors."""
    server = start_server(router, tmp_path_factory.mktemp("filled"), session, [
        f"replay.d1_capacity={D1_CAPACITY}", f"replay.d2_capacity={D2_CAPACITY}",
        "replay.d1_min_size=1", "replay.d2_min_size=1", "replay.pacing=off",
        "replay.snapshot_interval_s=0"])
    d1 = plan_d1(server.run, 1, ["a0", "a1", "a2"], 12, D1_CAPACITY)
    d2 = plan_d2(server.run, 2, D2_SENT)
    tokens = [declare_liveliness(session, server.keys, "actor", actor) for actor in ("a0", "a1")]
    try:
        publish(session, server.keys, d1.segments, "d1")
        publish(session, server.keys, d2, "d2")
        steps = sum(segment.n_steps for segment in d1.segments)
        wait_until(lambda: (s := server.status(session)) and s["d1"]["inserted"] == steps
                   and s["d2"]["inserted"] == D2_SENT, 20, "every message to be inserted")
        yield Filled(server, d1, d2)
    finally:
        for token in tokens:
            token.undeclare()
        assert server.stop() == 0, server.log.read_text()


def check_d1(session: zenoh.Session, filled: Filled) -> None:
    """Every stack sampled equals the naive stack of the frames sent, and every intact
    transition (and nothing else) can be drawn."""
    plan, expected = filled.d1, filled.d1.intact()
    assert filled.server.status(session)["d1"]["size"] == len(expected)
    seen = set()
    for answer in request_samples(session, filled.server.keys, "d1", [512] * 8):
        assert isinstance(answer, SampleReply)
        batch = answer.batch
        state, next_state = stacks(batch.frames, batch.state), stacks(batch.frames,
                                                                      batch.next_state)
        for row in range(len(batch)):
            actor, number, t = plan.by_uid[frame_uid(state[row, -1])]
            want = plan.naive(actor, number, t)
            assert state[row].tobytes() == want["state"].tobytes()
            assert next_state[row].tobytes() == want["next_state"].tobytes()
            assert batch.action[row] == want["action"]
            assert batch.goal[row] == want["goal"]
            assert batch.intrinsic[row] == np.float32(want["intrinsic"])
            assert batch.extrinsic[row] == np.float32(want["extrinsic"])
            assert bool(batch.done[row]) == want["done"]
            seen.add((actor, number, t))
    assert seen == expected


def check_d2(session: zenoh.Session, filled: Filled) -> None:
    """D2 holds the last D2_CAPACITY transitions sent, each intact."""
    sent = [(batch, i) for batch in filled.d2 for i in range(len(batch))]
    kept = {frame_uid(batch.start_state[i, 0]): (batch, i)
            for batch, i in sent[-D2_CAPACITY:]}
    assert filled.server.status(session)["d2"]["size"] == D2_CAPACITY
    seen = set()
    for answer in request_samples(session, filled.server.keys, "d2", [256, 256]):
        got = answer.batch
        rebuilt = {"start_state": stacks(got.frames, got.start_state),
                   "end_state": stacks(got.frames, got.end_state)}
        for row in range(len(got)):
            uid = frame_uid(rebuilt["start_state"][row, 0])
            batch, i = kept[uid]
            for name in ("start_state", "goal", "extrinsic_return", "end_state", "terminal",
                         "steps", "next_goals"):
                value = rebuilt[name] if name in rebuilt else getattr(got, name)
                assert value[row].tobytes() == getattr(batch, name)[i].tobytes(), name
            seen.add(uid)
    assert seen == set(kept)


@pytest.mark.slow
def test_d1_stacks_equal_the_frames_sent_across_episodes_actors_and_wraparound(session, filled):
    assert filled.d1.frames_written > 1.5 * D1_CAPACITY, "the ring must wrap"
    check_d1(session, filled)


def test_d2_transitions_come_back_intact_oldest_evicted(session, filled):
    check_d2(session, filled)


def test_status_names_the_attached_actors_sizes_and_memory(session, filled):
    status = filled.server.status(session)
    assert set(status["actors"]) == {"a0", "a1"}
    assert status["alive"]["actor"] == 2
    assert status["d1"]["capacity"] == D1_CAPACITY
    assert status["d1"]["nbytes"] / D1_CAPACITY / (84 * 84) <= 1.05
    assert status["ingest"]["queued"] == 0
    # It stores bytes: torch (2 CPU-seconds and about 220 MB a start) is never loaded.
    maps = Path(f"/proc/{filled.server.process.pid}/maps").read_text()
    assert "libtorch" not in maps


def _expected_reason(payload: bytes, kind: type) -> str:
    try:
        codec.decode(payload, LIMITS, kind)
    except codec.WireError as error:
        return error.reason
    raise AssertionError("the payload was expected to be invalid")


class BadInput:
    """Sends invalid payloads on the d1, d2 and sample keys and checks each is counted."""

    def __init__(self, session: zenoh.Session, server: Server) -> None:
        self.session, self.server, keys = session, server, server.keys
        self.d1 = declare_data_publisher(session, keys.d1("mallory"))
        self.d2 = declare_data_publisher(session, keys.d2("mallory"))
        assert wait_for_subscribers(self.d1, 10) and wait_for_subscribers(self.d2, 10)

    def rejected(self) -> collections.Counter:
        return collections.Counter(self.server.status(self.session)["rejected"])

    def send(self, key: str, payload: bytes) -> None:
        if key == "sample":
            replies = list(self.session.get(self.server.keys.sample, payload=payload,
                                            timeout=20))
            assert len(replies) == 1 and replies[0].err is not None
        else:
            getattr(self, key).put(payload)

    def expect(self, sends: list[tuple[str, bytes, str]]) -> None:
        """Send each (key, payload, reason) and wait until exactly these counts are added."""
        before = self.rejected()
        for key, payload, _ in sends:
            self.send(key, payload)
        added = collections.Counter(f"{key}.{reason}" for key, _, reason in sends)
        wait_until(lambda: self.rejected() - before == added, 20,
                   f"the rejections {dict(added)}")

    def close(self) -> None:
        self.d1.undeclare()
        self.d2.undeclare()


@pytest.fixture
def bad_input(session, filled) -> Iterator[BadInput]:
    sender = BadInput(session, filled.server)
    yield sender
    sender.close()
    assert filled.server.process.poll() is None, "the server must stay up"
    check_d1(session, filled)
    check_d2(session, filled)


KINDS = {"d1": D1Segment, "d2": D2Transitions, "sample": SampleRequest}


@pytest.mark.slow
def test_malformed_messages_are_rejected_counted_by_reason_and_change_nothing(filled, bad_input):
    segment = filled.d1.segments[0]
    good = {"d1": codec.encode(segment), "d2": codec.encode(filled.d2[0]),
            "sample": codec.encode(SampleRequest(learner(filled.server.keys), "d1", 32, 1))}
    body = {key: msgpack.unpackb(payload) for key, payload in good.items()}

    def pack(key: str, **changes) -> bytes:
        return msgpack.packb({**body[key], **changes})

    def array(values: np.ndarray) -> dict:
        return {"dtype": str(values.dtype), "shape": list(values.shape), "data": values.tobytes()}

    n = segment.n_steps
    sends = []
    for key in ("d1", "d2", "sample"):
        sends += [
            (key, good[key][:-7], "truncated"),
            (key, good[key][: len(good[key]) // 3], "truncated"),
            (key, b"\xc1not msgpack", "not_msgpack"),
            (key, b"\x00" * (64 * 2**20 + 1), "too_large"),
            (key, pack(key, v=1), "bad_version"),
            (key, pack(key, kind="params"), "bad_kind"),
            (key, pack(key, run="elsewhere"), "wrong_run"),
            (key, pack(key, id="../x"), "bad_name"),
        ]
    sends += [
        ("d1", pack("d1", frames=array(np.zeros((n + 1, 84, 84), np.float32))), "bad_dtype"),
        ("d1", pack("d1", frames=array(np.zeros((n + 1, 84, 80), np.uint8))), "bad_shape"),
        ("d1", pack("d1", action=array(np.full(n, 18, np.uint8))), "out_of_range"),
        ("d1", pack("d1", goal=array(np.full(n, 6, np.uint8))), "out_of_range"),
        ("d1", pack("d1", intrinsic=array(np.full(n, np.nan, np.float32))), "out_of_range"),
        ("d1", good["sample"], "bad_kind"),
        # Valid on the wire, but step 0 of an episode the server already holds.
        ("d1", good["d1"], "inconsistent"),
        ("d2", pack("d2", start_state=array(np.zeros((len(filled.d2[0]), 4, 84, 84),
                                                     np.int32))), "bad_dtype"),
        ("d2", pack("d2", steps=array(np.zeros(len(filled.d2[0]), np.int32))), "out_of_range"),
        ("sample", pack("sample", batch_size=0), "out_of_range"),
        ("sample", pack("sample", batch_size=4097), "out_of_range"),
        ("sample", pack("sample", table="d7"), "out_of_range"),
        ("sample", pack("sample", batch_size=2000), "too_large"),
        ("sample", b"", "truncated"),
    ]
    for key, payload, reason in sends:
        if reason not in ("wrong_run", "inconsistent") and not (key == "sample" and
                                                                reason == "too_large"):
            assert _expected_reason(payload, KINDS[key]) == reason, (key, reason)
    bad_input.expect(sends)


@pytest.mark.slow
@settings(max_examples=100, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.binary(max_size=3000))
def test_garbage_on_every_key_is_rejected_and_counted(filled, bad_input, payload):
    sends = [(key, payload, _expected_reason(payload, KINDS[key]))
             for key in ("d1", "d2", "sample")]
    bad_input.expect(sends)


@pytest.mark.slow
def test_a_snapshot_survives_sigterm_and_restart(session, filled):
    before = filled.server.status(session)
    assert filled.server.stop(signal.SIGTERM) == 0, filled.server.log.read_text()
    assert (filled.server.run_dir / "replay" / "snapshot.npz").is_file()
    filled.server.start(session)
    after = filled.server.status(session)
    for table in ("d1", "d2"):
        assert after[table]["size"] == before[table]["size"]
        assert after[table]["limiter_env_steps"] == before[table]["limiter_env_steps"]
    check_d1(session, filled)
    check_d2(session, filled)


# ---------------------------------------------------------------------------------------------
# flow control: the rate limiter, backpressure, priorities


@pytest.mark.slow
def test_not_ready_until_min_size_then_the_ratio_holds_and_a_flood_loses_nothing(
        router, session, tmp_path):
    # 2 samples per env step: updates_per_env_step 1/16 of batches of 32.
    server = start_server(router, tmp_path, session, [
        "replay.d1_min_size=200", "learner.updates_per_env_step=0.0625",
        "replay.error_buffer=64", "replay.ingest_queue=2", "replay.ingest_queue_mib=1",
        "replay.snapshot_interval_s=0"])
    try:
        [early] = request_samples(session, server.keys, "d1", [32])
        assert isinstance(early, NotReady) and "holds 0 of the 200" in early.reason

        plan = plan_d1(server.run, 3, ["b0", "b1"], 40, 20_000)
        steps = sum(segment.n_steps for segment in plan.segments)
        publish(session, server.keys, plan.segments, "d1")
        wait_until(lambda: server.status(session)["d1"]["inserted"] == steps, 30,
                   "every segment of the flood to be inserted")
        status = server.status(session)
        assert status["rejected_total"] == 0 and status["d1"]["size"] == steps
        wait_until(lambda: server.status(session)["d1"]["inserts_per_s"] > 0, 5,
                   "the insert rate to show")

        def sample_while_allowed(limit: int) -> int:
            sampled = 0
            for _ in range(limit):
                [answer] = request_samples(session, server.keys, "d1", [32])
                if isinstance(answer, NotReady):
                    assert "sampling ahead of experience" in answer.reason
                    return sampled
                sampled += 32
            raise AssertionError(f"still sampling after {limit} batches")

        # The count starts at the first request that finds D1 ready: a learner late to the
        # table gets the error buffer's worth, not a backlog of 2 per step of the flood.
        assert sample_while_allowed(10) == 64
        more = plan_d1(server.run, 4, ["b2", "b3"], 40, 20_000)
        more_steps = sum(segment.n_steps for segment in more.segments)
        publish(session, server.keys, more.segments, "d1")
        wait_until(lambda: server.status(session)["d1"]["inserted"] == steps + more_steps, 30,
                   "every segment of the second flood to be inserted")
        allowed = 2 * more_steps  # the buffer was spent above
        assert allowed - 32 < sample_while_allowed(allowed // 32 + 2) <= allowed
        d1 = server.status(session)["d1"]
        assert d1["configured_samples_per_env_step"] == 2.0
        assert 2.0 - 32 / more_steps <= d1["samples_per_env_step"] <= 2.0 + 64 / more_steps
    finally:
        assert server.stop(signal.SIGINT) == 0, server.log.read_text()


@pytest.mark.slow
def test_priority_updates_steer_prioritized_sampling(router, session, tmp_path):
    server = start_server(router, tmp_path, session, [
        "replay.sampler=prioritized", "replay.d2_capacity=16", "replay.d2_min_size=1",
        "replay.pacing=off", "replay.snapshot_interval_s=0"])
    try:
        publish(session, server.keys, plan_d2(server.run, 4, 16), "d2")
        wait_until(lambda: server.status(session)["d2"]["size"] == 16, 20, "16 d2 transitions")
        [first] = request_samples(session, server.keys, "d2", [512])
        indices = np.unique(first.batch.indices)
        assert len(indices) == 16
        favourite = int(indices[3])
        priorities = np.where(indices == favourite, 1e4, 1e-4).astype(np.float32)
        updates = declare_data_publisher(session, server.keys.priorities("0"))
        assert wait_for_subscribers(updates, 10)
        sender = learner(server.keys)
        updates.put(codec.encode(PriorityUpdate(sender, "d2", indices, priorities)))
        updates.put(codec.encode(PriorityUpdate(sender, "d1", indices, priorities)))

        def mostly_favourite() -> bool:
            [answer] = request_samples(session, server.keys, "d2", [256])
            return (answer.batch.indices == favourite).mean() > 0.9

        wait_until(mostly_favourite, 10, "sampling to follow the new priorities")
        # d1 holds nothing with those indices: refused by the table, counted.
        wait_until(lambda: server.status(session)["rejected"].get("priorities.inconsistent"),
                   10, "the d1 update to be refused")
        updates.undeclare()
    finally:
        assert server.stop() == 0, server.log.read_text()


# ---------------------------------------------------------------------------------------------
# options shared by every Zenoh subcommand


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, "replay")
    return parser.parse_args(argv)


def test_command_line_beats_the_zenoh_file_which_beats_the_config(tmp_path):
    file = tmp_path / "zenoh.json5"
    file.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:9001"]}}')
    config = Config()
    from_file = session_config(zenoh_settings(parse(["--zenoh-config", str(file)]), config))
    assert from_file.get_json("connect/endpoints") == '["tcp/127.0.0.1:9001"]'
    assert from_file.get_json("mode") == '"peer"'
    assert from_file.get_json("listen/endpoints") == '["tcp/127.0.0.1:0"]'
    assert from_file.get_json("scouting/multicast/enabled") == "false"
    cli = session_config(zenoh_settings(parse(
        ["--zenoh-config", str(file), "--connect", "tcp/127.0.0.1:9002", "--mode", "client"]),
        config))
    assert cli.get_json("connect/endpoints") == '["tcp/127.0.0.1:9002"]'
    assert cli.get_json("mode") == '"client"'
    plain = session_config(zenoh_settings(parse(["--run", "other"]), config))
    assert plain.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert config.run.name == "other"


def shared_memory_with_clients(config: Config) -> list[bool]:
    """Whether Zenoh shares memory with each client of a router, as the router's own admin space
    reports it, for a router and a client opened as hdqn's processes open them."""
    router_settings = zenoh_settings(parse(["--listen", "tcp/127.0.0.1:0"]), config)
    with open_session(dataclasses.replace(router_settings, admin_space=True),
                      mode="router") as router:
        [endpoint] = listening_locators(router)
        with open_session(zenoh_settings(parse(["--connect", endpoint]), config)):
            def clients() -> list[bool]:
                for reply in router.get(f"@/{router.zid()}/router", timeout=5.0):
                    if reply.ok is not None:
                        return [client["shm"] for client in
                                json.loads(reply.ok.payload.to_bytes())["sessions"]]
                return []
            return wait_until(clients, 10.0, "the client in the router's admin space")


def test_processes_share_no_zenoh_memory_unless_asked():
    # Zenoh keeps every pool a process received from mapped until it exits: with shared
    # memory, each restart of a peer would grow every other process on the host for good.
    assert shared_memory_with_clients(Config()) == [False]
    asked = Config()
    set_value(asked, "zenoh.shared_memory", True)
    assert shared_memory_with_clients(asked) == [True]


def test_bad_zenoh_options_say_what_is_wrong(tmp_path):
    with pytest.raises(ConfigError, match="run name"):
        zenoh_settings(parse(["--run", "a/b"]), Config())
    with pytest.raises(ConfigError, match="no such file"):
        zenoh_settings(parse(["--zenoh-config", str(tmp_path / "missing.json5")]), Config())
    with pytest.raises(Exception, match="connect endpoints"):
        session_config(zenoh_settings(parse(["--connect", "nonsense"]), Config()))
    with pytest.raises(ConfigError):
        Keys("default").d1("*")
