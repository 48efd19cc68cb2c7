"""A broadcast cut into parts and joined again: whole, in any order, bounded against lies."""

import numpy as np
import pytest

from hdqn.common.transport import codec
from hdqn.common.transport.messages import Params, ParamsPart, Sender, Stats
from hdqn.common.transport.params_parts import ASSEMBLING, ParamsAssembler, split_params

LEARNER = Sender("run", "learner", "0")
RNG = np.random.default_rng(0)
ARRAYS = {"controller.fc.weight": RNG.standard_normal((256, 300)).astype(np.float32),
          "meta.head.bias": RNG.standard_normal(7).astype(np.float32)}
PART = 64 * 1024


def broadcast(version: int) -> list[bytes]:
    return split_params(Params(LEARNER, version, ARRAYS, 0.25, 2, 1000, 50), part_bytes=PART)


def part(version: int = 1, index: int = 0, parts: int = 2, size: int = 10,
         data: bytes = b"12345") -> bytes:
    return codec.encode(ParamsPart(LEARNER, version, index, parts, size, data))


def test_parts_joined_in_any_order_give_the_broadcast_bit_for_bit():
    parts = broadcast(7)
    assert len(parts) == 5 and all(len(p) <= PART + 256 for p in parts)
    assembler = ParamsAssembler(codec.DEFAULT_LIMITS)
    order = RNG.permutation(len(parts))
    assert [assembler.add(parts[i]) for i in order[:-1]] == [None] * (len(parts) - 1)
    joined = assembler.add(parts[order[-1]])
    assert (joined.version, joined.epsilon, joined.phase, joined.updates) == (7, 0.25, 2, 50)
    assert all(np.array_equal(joined.arrays[name], array) for name, array in ARRAYS.items())
    assert assembler.incomplete == 0


def test_a_broadcast_left_incomplete_is_dropped_once_newer_ones_arrive_and_memory_stays_bounded():
    assembler = ParamsAssembler(codec.DEFAULT_LIMITS)
    first, *_ = broadcasts = [broadcast(version) for version in range(1, ASSEMBLING + 3)]
    for parts in broadcasts:  # every broadcast but its last part: the link cut each time
        assert all(assembler.add(p) is None for p in parts[:-1])
    assert assembler.incomplete == len(broadcasts) - ASSEMBLING
    assert assembler.add(first[-1]) is None  # dropped: its other parts are gone
    newest = assembler.add(broadcasts[-1][-1])
    assert newest.version == len(broadcasts)


def test_a_part_of_a_learner_that_rejoined_is_never_joined_with_its_predecessors():
    assembler = ParamsAssembler(codec.DEFAULT_LIMITS)
    before = broadcast(3)
    assembler.add(before[0])
    assembler.forget()
    assert assembler.incomplete == 1
    assert all(assembler.add(p) is None for p in before[1:])


@pytest.mark.parametrize("parts, reason", [
    ([part(parts=2), part(index=1, parts=3)], "out_of_range"),  # says 3 parts, its first 2
    ([part(size=10), part(index=1, size=12)], "out_of_range"),
    ([part(data=b"123456"), part(index=1, data=b"12345")], "too_large"),  # 11 of 10 bytes
    ([part(data=b"1234"), part(index=1, data=b"12345")], "bad_shape"),  # 9 of 10 bytes
    ([part(index=2)], "out_of_range"),
    ([part(parts=11)], "out_of_range"),  # more parts than bytes
    ([part(size=64 * 2**20 + 1)], "out_of_range"),  # beyond what the receiver takes
    ([part(parts=1, size=5)], "not_msgpack"),  # whole, but no message inside
])
def test_parts_that_do_not_make_their_broadcast_are_refused(parts, reason):
    assembler = ParamsAssembler(codec.DEFAULT_LIMITS)
    with pytest.raises(codec.WireError) as refused:
        for payload in parts:
            assembler.add(payload)
    assert refused.value.reason == reason


def test_a_whole_that_is_not_parameters_is_refused_as_the_codec_refuses_it():
    whole = codec.encode(Stats(LEARNER, {"return": 1.0}))
    wrapped = codec.encode(ParamsPart(LEARNER, 1, 0, 1, len(whole), whole))
    with pytest.raises(codec.WireError, match="expected params, got stats"):
        ParamsAssembler(codec.DEFAULT_LIMITS).add(wrapped)
