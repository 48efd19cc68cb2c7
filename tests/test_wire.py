"""The wire codec: every kind round-trips, and whatever else arrives is refused with a reason."""

from __future__ import annotations

import pickle

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdqn.common import wire
from hdqn.common.wire import WireError, WireLimits

ACTOR = wire.Sender("default", "actor", "a0")
REPLAY = wire.Sender("default", "replay", "0")
RNG = np.random.default_rng(7)


def segment(n: int = 5, first_step: int = 0, **changes) -> wire.D1Segment:
    fields = dict(
        sender=ACTOR, actor="a0", episode=3, first_step=first_step,
        frames=RNG.integers(0, 256, (n + (first_step == 0), 84, 84), dtype=np.uint8),
        action=RNG.integers(0, 18, n, dtype=np.uint8), goal=RNG.integers(0, 6, n, dtype=np.uint8),
        intrinsic=RNG.standard_normal(n).astype(np.float32),
        extrinsic=RNG.standard_normal(n).astype(np.float32),
        goal_reached=RNG.random(n) < 0.5, terminal=np.arange(n) == n - 1, episode_end=True)
    fields.update(changes)
    return wire.D1Segment(**fields)


def transitions(n: int = 3) -> wire.D2Transitions:
    return wire.D2Transitions(
        ACTOR, RNG.integers(0, 256, (n, 4, 84, 84), dtype=np.uint8),
        RNG.integers(0, 6, n, dtype=np.uint8), RNG.standard_normal(n).astype(np.float32),
        RNG.integers(0, 256, (n, 4, 84, 84), dtype=np.uint8), RNG.random(n) < 0.5,
        RNG.integers(1, 50, n, dtype=np.int32))


def d1_batch(n: int = 4, prioritized: bool = False) -> dict[str, np.ndarray]:
    spec = {**wire.D1_BATCH, **(wire.PRIORITY_BATCH if prioritized else {})}
    batch = {name: np.zeros((n, *shape), dtype) for name, (dtype, shape) in spec.items()}
    batch["s"] = RNG.integers(0, 256, batch["s"].shape, dtype=np.uint8)
    if prioritized:
        batch["weights"] = np.ones(n, np.float32)
    return batch


def every_kind() -> list[wire.Message]:
    return [
        segment(),
        segment(first_step=40, episode_end=False),
        transitions(),
        wire.SampleRequest(ACTOR, "d2", 32, 12),
        wire.SampleReply(REPLAY, "d1", 12, d1_batch()),
        wire.SampleReply(REPLAY, "d1", 13, d1_batch(prioritized=True)),
        wire.SampleReply(REPLAY, "d2", 14, {
            "s0": transitions(2).s0, "goal": np.array([0, 5], np.uint8),
            "F": np.array([1.0, 0.0], np.float32), "sN": transitions(2).sN,
            "terminal": np.array([True, False]), "steps": np.array([3, 9], np.int32)}),
        wire.NotReady(REPLAY, "d1", 15, "d1 holds 10 of the 500 transitions needed"),
        wire.PriorityUpdate(ACTOR, "d1", np.array([4, 9], np.int64),
                            np.array([0.5, 2.0], np.float32)),
        wire.Params(ACTOR, 7, {"q1.conv1.weight": RNG.standard_normal((32, 5, 8, 8)).astype(
            np.float32), "q2.fc.bias": np.zeros(6, np.float16)}, 0.35, 2, 1_000_000, 250_000),
        wire.Status(REPLAY, {"uptime_s": 3.5, "d1": {"size": 10, "sampler": "uniform"},
                             "ready": True}),
        wire.Stats(ACTOR, {"episode_return": 400.0, "episodes": 12}),
    ]


def same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
                and np.array_equal(a, b, equal_nan=False))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if hasattr(a, "__dataclass_fields__"):
        return type(a) is type(b) and all(same(getattr(a, f), getattr(b, f))
                                          for f in a.__dataclass_fields__)
    return a == b and type(a) is type(b)


@pytest.mark.parametrize("message", every_kind(), ids=lambda m: type(m).__name__)
def test_every_kind_round_trips_through_generic_and_own_decoder(message):
    payload = wire.encode(message)
    assert same(wire.decode(payload), message)
    kind = wire._BY_CLASS[type(message)].name
    assert same(getattr(wire, f"decode_{kind}")(payload), message)
    assert getattr(wire, f"encode_{kind}")(message) == payload


def test_decoded_arrays_are_read_only_views():
    decoded = wire.decode(wire.encode(segment()))
    assert not decoded.frames.flags.writeable


def test_a_kind_specific_decoder_refuses_another_kind():
    with pytest.raises(WireError) as caught:
        wire.decode_d2_transitions(wire.encode(segment()))
    assert caught.value.reason == "bad_kind"


def raw(message: wire.Message) -> dict:
    return msgpack.unpackb(wire.encode(message), raw=False)


def pack(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def reason_of(payload: bytes, limits: WireLimits = wire.DEFAULT_LIMITS) -> str:
    with pytest.raises(WireError) as caught:
        wire.decode(payload, limits)
    assert caught.value.detail, "every rejection says what was wrong"
    return caught.value.reason


def with_array(body: dict, name: str, array: np.ndarray) -> dict:
    body[name] = {"dtype": str(array.dtype), "shape": list(array.shape), "data": array.tobytes()}
    return body


def test_rejections_carry_a_machine_reason():
    payload = wire.encode(segment())
    assert reason_of(b"\xc1") == "not_msgpack"
    assert reason_of(pickle.dumps({"v": 1})) == "not_msgpack"
    assert reason_of(payload[:-1]) == "truncated"
    assert reason_of(payload[: len(payload) // 2]) == "truncated"
    assert reason_of(payload[:3]) == "truncated"
    assert reason_of(payload, WireLimits(max_payload=1000)) == "too_large"
    assert reason_of(pack({**raw(segment()), "v": 2})) == "bad_version"
    assert reason_of(pack({**raw(segment()), "v": True})) == "bad_version"
    assert reason_of(pack({**raw(segment()), "kind": "d3_segment"})) == "bad_kind"
    assert reason_of(pack(msgpack.ExtType(1, b"x"))) == "bad_type"
    assert reason_of(pack({**raw(segment()), "episode": msgpack.Timestamp(1)})) == "bad_type"
    assert reason_of(pack([1, 2])) == "bad_type"
    assert reason_of(pack({**raw(segment()), "episode": "3"})) == "bad_type"
    assert reason_of(pack({**raw(segment()), "actor": "a/b"})) == "bad_name"
    assert reason_of(pack({**raw(segment()), "id": "x\ny"})) == "bad_name"
    body = raw(segment())
    del body["episode"]
    assert reason_of(pack(body)) == "missing_field"
    body = raw(segment())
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
    assert reason_of(pack(with_array(raw(segment()), name, array))) == reason
    with pytest.raises(WireError) as caught:
        wire.encode(segment(**{name: array}))
    assert caught.value.reason == reason


def test_array_maps_that_lie_are_refused():
    body = raw(segment())
    body["frames"]["dtype"] = "object"
    assert reason_of(pack(body)) == "bad_dtype"
    body = raw(segment())
    body["frames"]["shape"] = [7, 84, 84]
    assert reason_of(pack(body)) == "bad_shape"
    body = raw(segment())
    body["frames"]["shape"] = [-6, 84, 84]
    assert reason_of(pack(body)) == "bad_shape"
    body = raw(segment())
    body["frames"]["data"] = "text"
    assert reason_of(pack(body)) == "bad_type"


def test_the_goal_bound_follows_the_limits():
    seven_goals = segment(goal=np.full(5, 6, np.uint8))
    with pytest.raises(WireError):
        wire.encode(seven_goals)
    limits = WireLimits(n_goals=7)
    assert wire.decode(wire.encode(seven_goals, limits), limits).goal.max() == 6


def test_segment_length_is_bounded():
    n = wire.DEFAULT_LIMITS.max_segment_steps + 1
    with pytest.raises(WireError) as caught:
        wire.encode(segment(n=n))
    assert caught.value.reason == "out_of_range"


def test_d2_and_requests_are_range_checked():
    bad_steps = transitions()
    body = with_array(raw(bad_steps), "steps", np.zeros(3, np.int32))
    assert reason_of(pack(body)) == "out_of_range"
    body = with_array(raw(bad_steps), "s0", np.zeros((3, 4, 84, 84), np.float32))
    assert reason_of(pack(body)) == "bad_dtype"
    request = raw(wire.SampleRequest(ACTOR, "d1", 32, 1))
    assert reason_of(pack({**request, "batch_size": 0})) == "out_of_range"
    assert reason_of(pack({**request, "batch_size": 4097})) == "out_of_range"
    assert reason_of(pack({**request, "table": "d3"})) == "out_of_range"
    assert reason_of(pack({**request, "request_id": -1})) == "out_of_range"


def test_sample_replies_must_hold_the_whole_batch():
    batch = d1_batch()
    del batch["done"]
    with pytest.raises(WireError) as caught:
        wire.encode(wire.SampleReply(REPLAY, "d1", 1, batch))
    assert caught.value.reason == "missing_field"
    batch = d1_batch(prioritized=True)
    del batch["weights"]
    with pytest.raises(WireError) as caught:
        wire.encode(wire.SampleReply(REPLAY, "d1", 1, batch))
    assert caught.value.reason == "missing_field"
    batch = d1_batch()
    batch["s_next"] = batch["s_next"][:3]
    with pytest.raises(WireError) as caught:
        wire.encode(wire.SampleReply(REPLAY, "d1", 1, batch))
    assert caught.value.reason == "bad_shape"


def test_params_take_float32_or_float16_only_and_counters_nest_once():
    with pytest.raises(WireError) as caught:
        wire.encode(wire.Params(ACTOR, 1, {"w": np.zeros(3)}, 1.0, 1, 0, 0))
    assert caught.value.reason == "bad_dtype"
    with pytest.raises(WireError) as caught:
        wire.encode(wire.Params(ACTOR, 1, {}, 1.5, 1, 0, 0))
    assert caught.value.reason == "out_of_range"
    with pytest.raises(WireError) as caught:
        wire.encode(wire.Status(REPLAY, {"a": {"b": {"c": 1}}}))
    assert caught.value.reason == "bad_type"
    with pytest.raises(WireError) as caught:
        wire.encode(wire.Stats(ACTOR, {"return": float("nan")}))
    assert caught.value.reason == "out_of_range"


def test_batch_nbytes_counts_the_reply_arrays():
    payload = wire.encode(wire.SampleReply(REPLAY, "d1", 1, d1_batch(32, prioritized=True)))
    assert wire.batch_nbytes("d1", 32) <= len(payload) < wire.batch_nbytes("d1", 32) + 1024


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_garbage_is_refused_with_a_wire_error_only(payload):
    try:
        wire.decode(payload)
    except WireError as error:
        assert error.reason in wire.REASONS


_VALID = [wire.encode(m) for m in every_kind()[:4]]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(_VALID), st.lists(st.tuples(st.integers(0, 10**7), st.integers(0, 255)),
                                         max_size=8), st.integers(0, 10**7))
def test_corrupted_messages_are_refused_or_still_valid(payload, flips, cut):
    data = bytearray(payload[: max(1, cut % (len(payload) + 1))])
    for position, value in flips:
        data[position % len(data)] = value
    try:
        message = wire.decode(bytes(data))
    except WireError as error:
        assert error.reason in wire.REASONS
    else:
        wire.encode(message)  # whatever got through passes the sender's checks too


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**64, 2**64 - 1), st.floats(),
                     st.text(max_size=20), st.binary(max_size=20))
_trees = st.recursive(_scalars, lambda children: st.one_of(
    st.lists(children, max_size=5), st.dictionaries(st.text(max_size=10), children, max_size=5)),
    max_leaves=20)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(wire.KINDS), st.dictionaries(
    st.sampled_from(["actor", "episode", "first_step", "frames", "action", "goal", "s0",
                     "table", "batch_size", "request_id", "batch", "arrays", "counters",
                     "values", "version", "epsilon2", "run", "role", "id"]), _trees))
def test_well_formed_maps_with_wrong_contents_are_refused(kind, fields):
    body = {"v": 1, "kind": kind, "run": "r", "role": "actor", "id": "0", **fields}
    try:
        payload = msgpack.packb(body, use_bin_type=True)
    except (OverflowError, ValueError):
        return
    try:
        wire.decode(payload)
    except WireError as error:
        assert error.reason in wire.REASONS
