"""Prioritized sampling: frequencies follow priority^alpha, importance weights, stale updates."""

from __future__ import annotations

import numpy as np
import pytest

from hdqn.common.transport.messages import Sender, Shapes
from hdqn.replay_server.d1 import D1Table
from hdqn.replay_server.d2 import D2Table
from tests.conftest import segment, transitions

SMALL = (2, 2)
TINY = Shapes((1, 1), 1, 18, 6)


def episode_segment(actor: str, n: int, episode_end: bool = True):
    return segment(np.random.default_rng(0), n, 0, Shapes(SMALL, 4, 18, 6),
                   Sender("r", "actor", actor), 0, episode_end)


def add(table: D2Table, n: int) -> None:
    table.add(transitions(np.random.default_rng(n), n, TINY))


def counts_of(table, rng, draws: int) -> dict[int, int]:
    indices = np.concatenate([table.sample(1000, rng).indices for _ in range(draws // 1000)])
    values, counts = np.unique(indices, return_counts=True)
    return dict(zip(values.tolist(), counts.tolist(), strict=True))


def chi_square(observed: dict[int, int], expected_share: dict[int, float]) -> float:
    total = sum(observed.values())
    return sum((observed.get(k, 0) - total * p) ** 2 / (total * p)
               for k, p in expected_share.items())


@pytest.mark.parametrize("alpha", [1.0, 0.6])
def test_d1_sampling_frequency_is_proportional_to_priority_to_the_alpha(alpha):
    table = D1Table(64, frame_shape=SMALL, sampler="prioritized", alpha=alpha, beta=0.5)
    table.add(episode_segment("a", 10))
    rng = np.random.default_rng(11)
    indices = np.unique(table.sample(500, rng).indices)
    assert len(indices) == 10
    priorities = np.arange(1, 11, dtype=np.float64)
    table.update_priorities(indices, priorities)
    share = priorities ** alpha / (priorities ** alpha).sum()
    observed = counts_of(table, rng, 200_000)
    assert set(observed) == set(indices.tolist())
    # 9 degrees of freedom: 27.9 is the 99.9% quantile of chi-square.
    assert chi_square(observed, dict(zip(indices.tolist(), share, strict=True))) < 27.9
    batch = table.sample(256, rng)
    mass = dict(zip(indices.tolist(), priorities ** alpha, strict=True))
    p = np.array([mass[i] for i in batch.indices.tolist()])
    assert np.allclose(batch.weights, (p.min() / p) ** 0.5, rtol=1e-6)
    assert batch.weights.max() == 1.0


def test_new_items_get_the_largest_priority_seen():
    table = D2Table(16, stack_shape=TINY.state, sampler="prioritized", alpha=1.0)
    rng = np.random.default_rng(3)
    add(table, 4)
    table.update_priorities(np.arange(4), np.array([1.0, 1.0, 1.0, 6.0]))
    add(table, 1)  # index 4 starts at priority 6
    share = {0: 1 / 15, 1: 1 / 15, 2: 1 / 15, 3: 6 / 15, 4: 6 / 15}
    assert chi_square(counts_of(table, rng, 100_000), share) < 18.5  # 4 dof, 99.9%


def test_stale_indices_are_ignored_and_unissued_ones_refused():
    table = D1Table(12, frame_shape=SMALL, sampler="prioritized")
    table.add(episode_segment("a", 5))
    old = table.sample(50, np.random.default_rng(0)).indices
    table.add(episode_segment("b", 5))
    table.add(episode_segment("c", 5))  # 18 frames written: a's are gone
    before = table.state_dict()["priorities"].copy()
    table.update_priorities(old, np.full(len(old), 100.0))
    assert np.array_equal(before, table.state_dict()["priorities"])
    with pytest.raises(ValueError, match="never issued"):
        table.update_priorities(np.array([18]), np.array([1.0]))
    with pytest.raises(ValueError, match="finite"):
        table.update_priorities(np.array([17]), np.array([np.nan]))
    with pytest.raises(ValueError, match="priorities: expected 2 numbers"):
        table.update_priorities(np.array([16, 17]), np.array([1.0]))


def test_a_priority_of_zero_never_makes_an_item_unreachable():
    table = D2Table(4, stack_shape=TINY.state, sampler="prioritized")
    add(table, 2)
    table.update_priorities(np.arange(2), np.zeros(2))
    batch = table.sample(200, np.random.default_rng(0))
    assert set(batch.indices.tolist()) == {0, 1}
