"""D2 storage: option transitions come back intact, the oldest leave first, bad input is refused."""

from __future__ import annotations

import numpy as np
import pytest

from hdqn.replay_server.storage import D2Table

SHAPE = (4, 84, 84)


def transitions(rng: np.random.Generator, n: int, shape=SHAPE) -> dict:
    return {
        "s0": rng.integers(0, 256, (n, *shape), dtype=np.uint8),
        "goal": rng.integers(0, 6, n).astype(np.uint8),
        "F": rng.normal(size=n).astype(np.float32),
        "sN": rng.integers(0, 256, (n, *shape), dtype=np.uint8),
        "terminal": rng.random(n) < 0.3,
        "steps": rng.integers(1, 500, n).astype(np.int32),
    }


def test_sampled_transitions_equal_what_was_added_and_the_oldest_are_evicted():
    rng = np.random.default_rng(0)
    table = D2Table(50)
    sent = []  # write order: sent[i] is the transition with index i
    for n in (7, 20, 13, 30, 9):
        batch = transitions(rng, n)
        assert table.add(**batch) == n
        sent.extend({k: v[i] for k, v in batch.items()} for i in range(n))
    assert len(table) == 50
    sample = table.sample(400, rng)
    assert set(sample["indices"].tolist()) == set(range(len(sent) - 50, len(sent)))
    for row, index in enumerate(sample["indices"].tolist()):
        for name, value in sent[index].items():
            assert np.array_equal(sample[name][row], value), name
    assert sample["s0"].dtype == np.uint8 and sample["steps"].dtype == np.int32
    assert sample["terminal"].dtype == np.bool_ and sample["F"].dtype == np.float32
    assert np.all(sample["weights"] == 1.0)


def test_default_d2_capacity_holds_the_papers_5e4_in_lazily_touched_memory():
    table = D2Table(50_000)
    assert table.nbytes == 50_000 * (2 * 4 * 84 * 84 + 1 + 4 + 1 + 4)


def good(rng):
    return transitions(rng, 3, (4, 2, 2))


@pytest.mark.parametrize(("change", "words"), [
    (lambda b: {**b, "s0": b["s0"][:2]}, "s0: expected shape (3, 4, 2, 2)"),
    (lambda b: {**b, "sN": b["sN"].astype(np.int16)}, "sN: expected uint8"),
    (lambda b: {**b, "steps": np.array([1, 0, 2])}, "steps: values must lie in 1.."),
    (lambda b: {**b, "F": np.array([0.0, np.inf, 1.0])}, "F: values must be finite"),
    (lambda b: {**b, "goal": np.array([1.5, 0, 0])}, "goal: expected integers"),
    (lambda b: {**b, "terminal": [True, False, True]}, "terminal: expected a numpy array"),
    (lambda b: {k: v[:0] for k, v in b.items()}, "expected 1..8 transitions, got 0"),
], ids=["short s0", "int16 stack", "zero steps", "inf F", "float goal", "list", "empty"])
def test_bad_transitions_are_refused_and_nothing_is_stored(change, words):
    rng = np.random.default_rng(1)
    table = D2Table(8, stack_shape=(4, 2, 2))
    table.add(**good(rng))
    before = table.sample(64, np.random.default_rng(5))
    with pytest.raises(ValueError) as raised:
        table.add(**change(good(rng)))
    assert words in str(raised.value), str(raised.value)
    assert len(table) == 3
    after = table.sample(64, np.random.default_rng(5))
    for name, value in before.items():
        assert np.array_equal(value, after[name]), name


def test_more_transitions_than_capacity_at_once_are_refused():
    table = D2Table(4, stack_shape=(4, 2, 2))
    with pytest.raises(ValueError, match=r"expected 1\.\.4 transitions, got 5"):
        table.add(**transitions(np.random.default_rng(2), 5, (4, 2, 2)))
    with pytest.raises(ValueError, match="no transition yet"):
        table.sample(1, np.random.default_rng(0))
