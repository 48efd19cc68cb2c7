"""The wire codec: every kind round-trips, and whatever else arrives is refused with a reason."""

from __future__ import annotations

import dataclasses
import pickle

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdqn.common.transport import codec
from hdqn.common.transport.codec import WireError, WireLimits
from hdqn.common.transport.messages import (
    SCHEMA_VERSION,
    Column,
    D1Batch,
    D1Segment,
    D2Batch,
    D2Transitions,
    NotReady,
    Params,
    ParamsPart,
    PriorityUpdate,
    ReplayProgress,
    SampleReply,
    SampleRequest,
    SharedSampleReply,
    Stats,
    Status,
    columns,
)
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from tests.conftest import (
    ACTOR,
    LIMITS,
    MONTEZUMA,
    REPLAY,
    d1_batch,
    d2_batch,
    segment,
    transitions,
)

RNG = np.random.default_rng(7)
PROGRESS = ReplayProgress(incarnation=2**62 + 5, env_steps=123_456)


def shared_reply(table: str, count: int) -> SharedSampleReply:
    """A same-host answer: `count` batches of 4 drawn from a real table, frames left there."""
    rng = np.random.default_rng(8)
    store = D1Table(64) if table == "d1" else D2Table(16)
    store.add(segment(rng, 30) if table == "d1" else transitions(rng, 9))
    refs, items, counts = store.sample_refs(4, rng, count)
    return SharedSampleReply(REPLAY, 3, PROGRESS, table, f"hdqn+r+0+1+00000000000000ff+{table}",
                             255, refs, items, counts)


def every_kind() -> list:
    return [
        segment(RNG),
        segment(RNG, first_step=40, episode_end=False),
        transitions(RNG),
        SampleRequest(ACTOR, "d2", 32, 12),
        SampleReply(REPLAY, 12, PROGRESS, d1_batch(RNG)),
        SampleReply(REPLAY, 14, PROGRESS, d2_batch(RNG)),
        shared_reply("d1", 3),
        shared_reply("d2", 2),
        NotReady(REPLAY, "d1", 15, PROGRESS, "d1 holds 10 of the 500 transitions needed"),
        PriorityUpdate(ACTOR, "d1", np.array([4, 9], np.int64), np.array([0.5, 2.0], np.float32)),
        Params(ACTOR, 7, {"controller.conv1.weight": RNG.standard_normal((32, 5, 8, 8)).astype(
            np.float32), "meta.fc.bias": np.zeros(6, np.float16)}, 0.35, 2, 1_000_000, 250_000),
        ParamsPart(ACTOR, 7, 2, 3, 2_500_000, b"\x00\xff" * 100),
        Status(REPLAY, {"uptime_s": 3.5, "d1": {"size": 10, "sampler": "uniform"},
                        "ready": True}),
        Stats(ACTOR, {"episode_return": 400.0, "episodes": 12.0}),
    ]


def same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and np.array_equal(a, b))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("message", every_kind(), ids=lambda m: type(m).__name__)
def test_every_kind_round_trips_and_names_its_kind(message):
    payload = codec.encode(message)
    assert same(codec.decode(payload, LIMITS), message)
    assert same(codec.decode(payload, LIMITS, type(message)), message)


def test_decoded_arrays_are_read_only_views():
    decoded = codec.decode(codec.encode(segment(RNG)), LIMITS)
    assert not decoded.frames.flags.writeable


def test_a_decoder_asked_for_one_kind_refuses_another():
    with pytest.raises(WireError) as caught:
        codec.decode(codec.encode(segment(RNG)), LIMITS, D2Transitions)
    assert caught.value.reason == "bad_kind"


def test_a_process_without_shapes_takes_no_data():
    with pytest.raises(WireError) as caught:
        codec.decode(codec.encode(segment(RNG)))
    assert caught.value.reason == "bad_kind"
    assert codec.decode(codec.encode(Stats(ACTOR, {"x": 1.0}))).values == {"x": 1.0}


def raw(message: object) -> dict:
    return msgpack.unpackb(codec.encode(message), raw=False)


def pack(body: object) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def reason_of(payload: bytes, limits: WireLimits = LIMITS) -> str:
    with pytest.raises(WireError) as caught:
        codec.decode(payload, limits)
    assert caught.value.detail, "every rejection says what was wrong"
    return caught.value.reason


def with_array(body: dict, name: str, array: np.ndarray) -> dict:
    body[name] = {"dtype": str(array.dtype), "shape": list(array.shape), "data": array.tobytes()}
    return body


def test_rejections_carry_a_machine_reason():
    good = segment(RNG)
    payload = codec.encode(good)
    assert reason_of(b"\xc1") == "not_msgpack"
    assert reason_of(pickle.dumps({"v": 2})) == "not_msgpack"
    assert reason_of(payload[:-1]) == "truncated"
    assert reason_of(payload[: len(payload) // 2]) == "truncated"
    assert reason_of(payload[:3]) == "truncated"
    assert reason_of(payload, WireLimits(MONTEZUMA, max_payload=1000)) == "too_large"
    assert reason_of(pack({**raw(good), "v": 1})) == "bad_version"
    assert reason_of(pack({**raw(good), "v": True})) == "bad_version"
    assert reason_of(pack({**raw(good), "kind": "d3_segment"})) == "bad_kind"
    assert reason_of(pack(msgpack.ExtType(1, b"x"))) == "bad_type"
    assert reason_of(pack({**raw(good), "episode": msgpack.Timestamp(1)})) == "bad_type"
    assert reason_of(pack([1, 2])) == "bad_type"
    assert reason_of(pack({**raw(good), "episode": "3"})) == "bad_type"
    assert reason_of(pack({**raw(good), "id": "a/b"})) == "bad_name"
    assert reason_of(pack({**raw(good), "id": "x\ny"})) == "bad_name"
    body = raw(good)
    del body["episode"]
    assert reason_of(pack(body)) == "missing_field"
    body = raw(good)
    del body["frames"]["data"]
    assert reason_of(pack(body)) == "missing_field"


@pytest.mark.parametrize("name, array, reason", [
    ("frames", np.zeros((6, 84, 84), np.float32), "bad_dtype"),
    ("frames", np.zeros((6, 84, 83), np.uint8), "bad_shape"),
    ("frames", np.zeros((5, 84, 84), np.uint8), "bad_shape"),  # the reset frame is missing
    ("action", np.zeros(5, np.int64), "bad_dtype"),
    ("action", np.full(5, 18, np.uint8), "out_of_range"),
    ("goal", np.full(5, 6, np.uint8), "out_of_range"),
    ("intrinsic", np.full(5, np.nan, np.float32), "out_of_range"),
    ("extrinsic", np.full(5, np.inf, np.float32), "out_of_range"),
    ("terminal", np.full(5, 2, np.uint8).view(np.bool_), "out_of_range"),
    ("goal_reached", np.zeros(4, np.bool_), "bad_shape"),
])
def test_a_d1_segment_with_a_bad_array_is_refused(name, array, reason):
    assert reason_of(pack(with_array(raw(segment(RNG)), name, array))) == reason


def test_array_maps_that_lie_are_refused():
    for key, value, reason in (("dtype", "object", "bad_dtype"), ("shape", [7, 84, 84],
                                                                   "bad_shape"),
                               ("shape", [-6, 84, 84], "bad_shape"), ("data", "text", "bad_type")):
        body = raw(segment(RNG))
        body["frames"][key] = value
        assert reason_of(pack(body)) == reason


def test_the_goal_and_frame_bounds_follow_the_run_shapes():
    seven_goals = codec.encode(segment(RNG, goal=np.full(5, 6, np.uint8)))
    assert reason_of(seven_goals) == "out_of_range"
    seven = WireLimits(dataclasses.replace(MONTEZUMA, n_goals=7))
    assert codec.decode(seven_goals, seven).goal.max() == 6
    grid = WireLimits(dataclasses.replace(MONTEZUMA, frame=(10, 8, 8), stack=1))
    assert reason_of(codec.encode(segment(RNG)), grid) == "bad_shape"


def test_segment_length_is_bounded():
    n = LIMITS.max_segment_steps + 1
    assert reason_of(codec.encode(segment(RNG, n=n))) == "out_of_range"


def test_d2_transitions_and_requests_are_range_checked():
    good = transitions(RNG)
    assert reason_of(pack(with_array(raw(good), "steps", np.zeros(3, np.int32)))) \
        == "out_of_range"
    assert reason_of(pack(with_array(raw(good), "start_state", np.zeros(
        (3, 4, 84, 84), np.float32)))) == "bad_dtype"
    no_goal = np.zeros((3, 6), bool)
    assert reason_of(pack(with_array(raw(good), "next_goals", no_goal))) == "out_of_range"
    request = raw(SampleRequest(ACTOR, "d1", 32, 1))
    assert reason_of(pack({**request, "batch_size": 0})) == "out_of_range"
    assert reason_of(pack({**request, "batch_size": 4097})) == "out_of_range"
    assert reason_of(pack({**request, "table": "d3"})) == "out_of_range"
    assert reason_of(pack({**request, "request_id": -1})) == "out_of_range"


def test_sample_replies_must_hold_the_whole_batch_and_index_only_its_frames():
    body = raw(SampleReply(REPLAY, 1, PROGRESS, d1_batch(RNG)))
    del body["batch"]["weights"]
    assert reason_of(pack(body)) == "missing_field"
    body = raw(SampleReply(REPLAY, 1, PROGRESS, d1_batch(RNG)))
    with_array(body["batch"], "next_state", np.full((4, 4), 8, np.int32))  # 8 frames: 0..7
    assert reason_of(pack(body)) == "out_of_range"
    body = raw(SampleReply(REPLAY, 1, PROGRESS, d1_batch(RNG)))
    with_array(body["batch"], "state", np.zeros((3, 4), np.int32))
    assert reason_of(pack(body)) == "bad_shape"
    body = raw(SampleReply(REPLAY, 1, PROGRESS, d2_batch(RNG)))
    body["table"] = "d1"  # a d2 batch under the name of d1
    assert reason_of(pack(body)) == "missing_field"
    body = raw(NotReady(REPLAY, "d1", 1, PROGRESS, "wait"))
    body["progress"] = {"incarnation": 1}
    assert reason_of(pack(body)) == "missing_field"


def test_same_host_answers_hold_whole_batches_that_index_only_their_own_frames():
    def refused(body: dict, reason: str, says: str, limits: WireLimits = LIMITS) -> None:
        with pytest.raises(WireError, match=says) as caught:
            codec.decode(pack(body), limits)
        assert caught.value.reason == reason

    counts = shared_reply("d1", 3).frame_counts
    body = raw(shared_reply("d1", 3))
    with_array(body, "frame_counts", counts + np.array([1, 0, 0]))  # one slot more than sent
    refused(body, "out_of_range", "frame_counts: expected 3 counts in 1..32 summing to")
    body = raw(shared_reply("d1", 3))
    assert counts.sum() - 2 > 32
    with_array(body, "frame_counts", np.array([counts.sum() - 2, 1, 1]))
    refused(body, "out_of_range", "frame_counts")  # a batch of 4: two stacks of 4 an item, 32
    body = raw(shared_reply("d1", 3))
    with_array(body, "frame_counts", np.array([1, counts[0] + counts[1] - 1, counts[2]]))
    refused(body, "out_of_range", "state rows beyond their batch's frames")
    body = raw(shared_reply("d1", 3))
    with_array(body, "frame_counts", np.array([counts.sum() - 4, 1, 1, 1, 1]))
    refused(body, "bad_shape", "12 items do not make 5 batches")
    refused(raw(shared_reply("d1", 3)), "out_of_range", "frame_counts \\(batches\\)",
            dataclasses.replace(LIMITS, max_batches=2))
    body = raw(shared_reply("d2", 2))
    with_array(body, "frame_counts", np.array([3, 5], np.int64))  # d2: one slot per item
    refused(body, "out_of_range", "frame_counts: expected 2 counts in 4..4")
    for name in ("slots", "generations"):
        body = raw(shared_reply("d2", 2))
        with_array(body, name, np.arange(-1, 7, dtype=np.int64))
        refused(body, "out_of_range", f"{name}: every value must be >= 0")
        body = raw(shared_reply("d2", 2))
        with_array(body, name, np.arange(8, dtype=np.int32))
        refused(body, "bad_dtype", f"{name}: expected int64")
    body = raw(shared_reply("d2", 2))
    del body["file"]
    refused(body, "missing_field", "file")


def _breaking(spec: Column, good: np.ndarray) -> np.ndarray | None:
    """`good` with one value outside the column's declared bounds, or None when it has none."""
    bad = good.copy()
    flat = bad.reshape(len(bad), -1)
    if spec.below:
        flat[0, 0] = {"n_actions": MONTEZUMA.n_actions, "n_goals": MONTEZUMA.n_goals,
                      "frame_rows": 10**6}[spec.below]
    elif spec.at_least is not None:
        flat[0, 0] = spec.at_least - 1
    elif spec.finite:
        flat[0, 0] = np.nan
    elif spec.nonnegative:
        flat[0, 0] = -1
    elif spec.any_true:
        flat[0] = False
    else:
        return None
    return bad


def _data_messages() -> list:
    return [(segment(RNG), D1Segment, None), (transitions(RNG), D2Transitions, None),
            (SampleReply(REPLAY, 1, PROGRESS, d1_batch(RNG)), D1Batch, "batch"),
            (SampleReply(REPLAY, 1, PROGRESS, d2_batch(RNG)), D2Batch, "batch"),
            (PriorityUpdate(ACTOR, "d2", np.array([4, 9], np.int64),
                            np.array([0.5, 2.0], np.float32)), PriorityUpdate, None)]


@pytest.mark.parametrize("message, record, nested", _data_messages(),
                         ids=lambda x: x.__name__ if isinstance(x, type) else "")
def test_every_declared_column_is_checked_on_arrival(message, record, nested):
    """The codec's checks come from the column declarations: each column refuses another
    dtype, another item count and every bound it declares."""
    assert columns(record), "the record declares its columns"
    decoded = codec.decode(codec.encode(message), LIMITS)
    for spec in columns(record):
        good = getattr(getattr(decoded, nested) if nested else decoded, spec.name)
        body = raw(message)
        target = body[nested] if nested else body
        wrong_dtype = good.astype(np.float32 if spec.dtype != "float32" else np.int32)
        with_array(target, spec.name, wrong_dtype)
        assert reason_of(pack(body)) == "bad_dtype", spec.name
        body = raw(message)
        target = body[nested] if nested else body
        with_array(target, spec.name, np.concatenate([good, good[:1]]))
        assert reason_of(pack(body)) in ("bad_shape", "out_of_range"), spec.name
        broken = _breaking(spec, good)
        if broken is not None:
            body = raw(message)
            target = body[nested] if nested else body
            with_array(target, spec.name, broken)
            assert reason_of(pack(body)) == "out_of_range", spec.name


def test_replay_tables_store_the_declared_columns():
    d2 = D2Table(8, MONTEZUMA.state, MONTEZUMA.n_goals)
    d2.add(transitions(RNG))
    stored = d2.state_dict()
    for spec in columns(D2Transitions):
        assert stored[spec.name].dtype == np.dtype(spec.dtype), spec.name
        assert stored[spec.name].shape[1:] == spec.item_shape(MONTEZUMA.dims), spec.name
    d1 = D1Table(64, MONTEZUMA.frame, MONTEZUMA.stack)
    d1.add(segment(RNG))
    batch = d1.sample(4, RNG)
    for spec in columns(D1Batch):
        column = getattr(batch, spec.name)
        assert column.dtype == np.dtype(spec.dtype), spec.name
        assert column.shape == (4, *spec.item_shape(MONTEZUMA.dims)), spec.name


def test_params_take_finite_float32_or_float16_only_and_counters_nest_once():
    def params(**changes) -> bytes:
        fields = dict(sender=ACTOR, version=1, arrays={"q.w": np.zeros(3, np.float32)},
                      epsilon=1.0, phase=1, env_steps=0, updates=0)
        return codec.encode(Params(**{**fields, **changes}))

    assert reason_of(params(arrays={"q.w": np.zeros(3, np.int32)})) == "bad_dtype"
    with pytest.raises(WireError) as caught:  # what the wire has no dtype for is not sent
        params(arrays={"q.w": np.zeros(3)})
    assert caught.value.reason == "bad_dtype"
    assert reason_of(params(arrays={"q.w": np.full(3, np.nan, np.float32)})) == "out_of_range"
    assert reason_of(params(epsilon=1.5)) == "out_of_range"
    assert reason_of(params(version=-1)) == "out_of_range"
    assert reason_of(codec.encode(Status(REPLAY, {"a": {"b": {"c": 1}}}))) == "bad_type"
    assert reason_of(codec.encode(Stats(ACTOR, {"return": float("nan")}))) == "out_of_range"


@pytest.mark.parametrize(("table", "n_step"), [("d1", 1), ("d1", 3), ("d2", 1)])
def test_batch_nbytes_bounds_the_reply(table, n_step):
    batch = d1_batch(RNG, 32) if table == "d1" else d2_batch(RNG, 32)
    if table == "d1":  # the most frames a d1 batch of 32 can need: 5 per transition, or 8
        per_item = 5 if n_step == 1 else 8  # with windows (s and the stack at the window's end)
        batch = dataclasses.replace(batch, frames=np.zeros((32 * per_item, 84, 84), np.uint8))
    payload = codec.encode(SampleReply(REPLAY, 1, PROGRESS, batch))
    assert codec.batch_nbytes(MONTEZUMA, table, 32, n_step) <= len(payload) \
        < codec.batch_nbytes(MONTEZUMA, table, 32, n_step) + 2048


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_garbage_is_refused_with_a_wire_error_only(payload):
    try:
        message = codec.decode(payload, LIMITS)
    except WireError as error:
        assert error.reason in codec.REASONS
    else:  # bytes that happen to decode are a valid message: it survives a round trip
        assert same(codec.decode(codec.encode(message), LIMITS), message)


_VALID = [codec.encode(m) for m in every_kind()]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_VALID), st.lists(st.tuples(st.integers(0, 10**7), st.integers(0, 255)),
                                         max_size=8), st.integers(0, 10**7))
def test_corrupted_messages_are_refused_or_decode_to_valid_ones(payload, flips, cut):
    data = bytearray(payload[: max(1, cut % (len(payload) + 1))])
    for position, value in flips:
        data[position % len(data)] = value
    try:
        message = codec.decode(bytes(data), LIMITS)
    except WireError as error:
        assert error.reason in codec.REASONS
    else:  # whatever got through decodes the same again after a round trip
        assert same(codec.decode(codec.encode(message), LIMITS), message)


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**64, 2**64 - 1), st.floats(),
                     st.text(max_size=20), st.binary(max_size=20))
_trees = st.recursive(_scalars, lambda children: st.one_of(
    st.lists(children, max_size=5), st.dictionaries(st.text(max_size=10), children, max_size=5)),
    max_leaves=20)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(codec.KINDS), st.dictionaries(
    st.sampled_from(["episode", "first_step", "frames", "action", "goal", "start_state",
                     "table", "batch_size", "request_id", "batch", "arrays", "counters",
                     "values", "version", "epsilon", "progress", "part", "parts", "size", "data",
                     "run", "role", "id"]), _trees))
def test_well_formed_maps_with_wrong_contents_are_refused(kind, fields):
    body = {"v": SCHEMA_VERSION, "kind": kind, "run": "r", "role": "actor", "id": "0", **fields}
    try:
        payload = msgpack.packb(body, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    try:
        message = codec.decode(payload, LIMITS)
    except WireError as error:
        assert error.reason in codec.REASONS
    else:  # a map that decodes must be a valid message, which survives a round trip
        assert same(codec.decode(codec.encode(message), LIMITS), message)
