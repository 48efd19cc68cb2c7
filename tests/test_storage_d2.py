"""D2 storage: option transitions come back intact, the oldest leave first."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hdqn.common.transport.messages import Shapes, stacks
from hdqn.replay_server.d2 import D2Table
from tests.conftest import MONTEZUMA, transitions

FIELDS = ("start_state", "goal", "extrinsic_return", "end_state", "terminal", "steps",
          "next_goals")


def test_sampled_transitions_equal_what_was_added_and_the_oldest_are_evicted():
    rng = np.random.default_rng(0)
    table = D2Table(50)
    sent = []  # write order: sent[i] is the transition with index i
    for n in (7, 20, 13, 30, 9):
        batch = transitions(rng, n)
        assert table.add(batch) == n
        sent.extend({name: getattr(batch, name)[i] for name in FIELDS} for i in range(n))
    assert len(table) == 50
    sample = table.sample(400, rng)
    rebuilt = {"start_state": stacks(sample.frames, sample.start_state),
               "end_state": stacks(sample.frames, sample.end_state),
               **{name: getattr(sample, name) for name in FIELDS[1:] if name != "end_state"}}
    assert set(sample.indices.tolist()) == set(range(len(sent) - 50, len(sent)))
    for row, index in enumerate(sample.indices.tolist()):
        for name, value in sent[index].items():
            assert np.array_equal(rebuilt[name][row], value), name
    assert sample.frames.dtype == np.uint8 and sample.steps.dtype == np.int32
    assert sample.terminal.dtype == np.bool_ and sample.extrinsic_return.dtype == np.float32
    assert np.all(sample.weights == 1.0)


def test_default_d2_capacity_holds_the_papers_5e4_in_lazily_touched_memory():
    table = D2Table(50_000)
    assert table.nbytes == 50_000 * (2 * 4 * 84 * 84 + 1 + 4 + 1 + 4 + 6 + 8)  # + generation


def test_more_transitions_than_capacity_at_once_are_refused_and_nothing_is_stored():
    small = Shapes((2, 2), 4, 18, 6)
    table = D2Table(4, stack_shape=small.state)
    with pytest.raises(ValueError, match=r"5 do not fit a table of 4"):
        table.add(transitions(np.random.default_rng(2), 5, small))
    assert len(table) == 0
    with pytest.raises(ValueError, match="no transition yet"):
        table.sample(1, np.random.default_rng(0))


def test_the_goal_count_follows_the_domain():
    seven = dataclasses.replace(MONTEZUMA, n_goals=7)
    table = D2Table(8, n_goals=7)
    table.add(transitions(np.random.default_rng(3), 3, seven))
    assert table.sample(2, np.random.default_rng(0)).next_goals.shape == (2, 7)
