"""Prioritized sampling: frequencies follow priority^alpha, importance weights, stale updates."""

from __future__ import annotations

import numpy as np
import pytest

from hdqn.replay_server.storage import D1Table, D2Table

SMALL = (2, 2)


def episode_segment(actor: str, n: int, episode_end: bool = True) -> dict:
    return {
        "actor": actor, "episode": 0, "first_step": 0,
        "frames": np.arange(n + 1, dtype=np.uint8)[:, None, None].repeat(4, 1).reshape(-1, 2, 2),
        "action": np.zeros(n, np.uint8), "goal": np.zeros(n, np.uint8),
        "intrinsic": np.zeros(n, np.float32), "extrinsic": np.zeros(n, np.float32),
        "goal_reached": np.zeros(n, bool), "terminal": np.zeros(n, bool),
        "episode_end": episode_end,
    }


def counts_of(table, rng, draws: int) -> dict[int, int]:
    indices = np.concatenate([table.sample(1000, rng)["indices"] for _ in range(draws // 1000)])
    values, counts = np.unique(indices, return_counts=True)
    return dict(zip(values.tolist(), counts.tolist(), strict=True))


def chi_square(observed: dict[int, int], expected_share: dict[int, float]) -> float:
    total = sum(observed.values())
    return sum((observed.get(k, 0) - total * p) ** 2 / (total * p)
               for k, p in expected_share.items())


@pytest.mark.parametrize("alpha", [1.0, 0.6])
def test_d1_sampling_frequency_is_proportional_to_priority_to_the_alpha(alpha):
    table = D1Table(64, frame_shape=SMALL, sampler="prioritized", alpha=alpha, beta=0.5)
    table.add_segment(**episode_segment("a", 10))
    rng = np.random.default_rng(11)
    indices = np.unique(table.sample(500, rng)["indices"])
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
    p = np.array([mass[i] for i in batch["indices"].tolist()])
    assert np.allclose(batch["weights"], (p.min() / p) ** 0.5, rtol=1e-6)
    assert batch["weights"].max() == 1.0


def test_new_items_get_the_largest_priority_seen():
    table = D2Table(16, stack_shape=(1, 1, 1), sampler="prioritized", alpha=1.0)
    rng = np.random.default_rng(3)

    def add(n):
        table.add(np.zeros((n, 1, 1, 1), np.uint8), np.zeros(n, np.uint8),
                  np.zeros(n, np.float32), np.zeros((n, 1, 1, 1), np.uint8),
                  np.zeros(n, bool), np.ones(n, np.int32))

    add(4)
    table.update_priorities(np.arange(4), np.array([1.0, 1.0, 1.0, 6.0]))
    add(1)  # index 4 starts at priority 6
    share = {0: 1 / 15, 1: 1 / 15, 2: 1 / 15, 3: 6 / 15, 4: 6 / 15}
    assert chi_square(counts_of(table, rng, 100_000), share) < 18.5  # 4 dof, 99.9%


def test_stale_indices_are_ignored_and_unissued_ones_refused():
    table = D1Table(12, frame_shape=SMALL, sampler="prioritized")
    table.add_segment(**episode_segment("a", 5))
    old = table.sample(50, np.random.default_rng(0))["indices"]
    table.add_segment(**episode_segment("b", 5))
    table.add_segment(**episode_segment("c", 5))  # 18 frames written: a's are gone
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
    table = D2Table(4, stack_shape=(1, 1, 1), sampler="prioritized")
    n = 2
    table.add(np.zeros((n, 1, 1, 1), np.uint8), np.zeros(n, np.uint8), np.zeros(n, np.float32),
              np.zeros((n, 1, 1, 1), np.uint8), np.zeros(n, bool), np.ones(n, np.int32))
    table.update_priorities(np.arange(2), np.zeros(2))
    batch = table.sample(200, np.random.default_rng(0))
    assert set(batch["indices"].tolist()) == {0, 1}
