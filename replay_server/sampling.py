"""Drawing slots of a replay ring: uniformly, or in proportion to priority through a sum tree.

Both tables keep their items in a ring of slots, and some slots hold nothing sampleable (D1's
first frame of an episode, a transition whose older frames were overwritten). The sampler draws
candidate slots vectorised and rejects those the table calls invalid, which keeps the hot path
free of per-item Python; conditioning a uniform or proportional draw on validity leaves it
uniform or proportional over the valid slots. A degenerate table (almost nothing valid) falls
back to listing the valid slots, so a draw always succeeds in bounded time.

The helpers below it are what both tables share about a ring: writing across its end, the
write counts that serve as sample indices (so an index goes stale when its item is
overwritten), and checking the state dicts of snapshots with errors that name the field.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

SAMPLERS = ("uniform", "prioritized")
# Priorities below this are raised to it, so that no valid item becomes unreachable.
MIN_PRIORITY = 1e-6
_REJECTION_ROUNDS = 8


class SumTree:
    """Priorities in the leaves of a complete binary tree stored flat; each node sums its children.

    Node 1 is the root, node i has children 2i and 2i+1, leaves start at `leaves`. Inner nodes
    are recomputed from their children on every update, so float error never accumulates.
    """

    def __init__(self, capacity: int) -> None:
        self.leaves = 1 << max(1, (capacity - 1).bit_length())
        self.tree = np.zeros(2 * self.leaves, np.float64)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def get(self, slots: np.ndarray) -> np.ndarray:
        return self.tree[self.leaves + slots]

    def set(self, slots: np.ndarray, values: np.ndarray | float) -> None:
        """Set leaves and refresh their ancestors, one level of the tree at a time."""
        if len(slots) == 0:
            return
        nodes = self.leaves + np.asarray(slots, np.int64)
        self.tree[nodes] = values
        nodes = np.unique(nodes >> 1)
        while True:
            self.tree[nodes] = self.tree[2 * nodes] + self.tree[2 * nodes + 1]
            if nodes[0] == 1:
                return
            nodes = np.unique(nodes >> 1)

    def rebuild(self) -> None:
        """Recompute every inner node from the leaves (after loading leaves in bulk)."""
        width = self.leaves
        while width > 1:
            half = width // 2
            self.tree[half:width] = self.tree[width:2 * width:2] + self.tree[width + 1:2 * width:2]
            width = half

    def find(self, values: np.ndarray) -> np.ndarray:
        """The leaf whose prefix-sum interval holds each value (values in [0, total))."""
        nodes = np.ones(len(values), np.int64)
        remaining = values.astype(np.float64, copy=True)
        for _ in range(self.leaves.bit_length() - 1):
            left = 2 * nodes
            left_sum = self.tree[left]
            go_right = remaining >= left_sum
            remaining -= np.where(go_right, left_sum, 0.0)
            nodes = left + go_right
        return nodes - self.leaves


class SlotSampler:
    """Draws valid slots of one table and, when prioritized, keeps their priorities.

    Importance weights are (P(i))^-beta normalised by the largest weight in the batch, as
    Dopamine does, so they lie in (0, 1] and need no global minimum priority.
    """

    def __init__(self, capacity: int, kind: str, alpha: float, beta: float) -> None:
        if kind not in SAMPLERS:
            raise ValueError(f"sampler: expected one of {', '.join(SAMPLERS)}, got {kind!r}")
        if not 0.0 <= alpha <= 1.0 or not 0.0 <= beta <= 1.0:
            raise ValueError(f"alpha and beta must lie in [0, 1], got alpha={alpha}, beta={beta}")
        self.kind = kind
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.max_priority = 1.0
        self.tree = SumTree(capacity) if kind == "prioritized" else None

    @property
    def prioritized(self) -> bool:
        return self.tree is not None

    @property
    def nbytes(self) -> int:
        return 0 if self.tree is None else self.tree.tree.nbytes

    def on_write(self, slots: np.ndarray, valid: np.ndarray) -> None:
        """New items start at the largest priority seen, so each is sampled soon at least once."""
        if self.tree is not None:
            self.tree.set(slots, np.where(valid, self.max_priority ** self.alpha, 0.0))

    def update(self, slots: np.ndarray, priorities: np.ndarray) -> None:
        if self.tree is None:
            raise ValueError("this table samples uniformly: it keeps no priorities to update")
        if len(slots) == 0:
            return
        raised = np.maximum(priorities.astype(np.float64), MIN_PRIORITY)
        self.max_priority = max(self.max_priority, float(raised.max()))
        self.tree.set(slots, raised ** self.alpha)

    def draw(self, batch_size: int, rng: np.random.Generator, filled: int, valid_count: int,
             is_valid: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """`batch_size` valid slots of [0, filled) (with replacement) and their weights."""
        parts: list[np.ndarray] = []
        needed = batch_size
        for _ in range(_REJECTION_ROUNDS):
            draws = needed + needed // 4 + 8
            if self.tree is None:
                draws = int(np.ceil(draws * filled / valid_count))
                if draws > filled:
                    break
                candidates = rng.integers(0, filled, draws)
                keep = is_valid(candidates)
            else:
                candidates = self.tree.find(rng.random(draws) * self.tree.total)
                keep = (candidates < filled) & (self.tree.get(candidates) > 0)
                keep[keep] = is_valid(candidates[keep])
                # Items that became invalid since they were written stop taking probability mass.
                self.tree.set(np.unique(candidates[~keep]), 0.0)
            parts.append(candidates[keep][:needed])
            needed -= len(parts[-1])
            if needed == 0:
                break
        if needed:
            parts.append(self._draw_listed(needed, rng, filled, is_valid))
        slots = np.concatenate(parts)
        return slots, self._weights(slots)

    def _draw_listed(self, count: int, rng: np.random.Generator, filled: int,
                     is_valid: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        everything = np.arange(filled)
        valid = is_valid(everything)
        listed = everything[valid]
        if self.tree is None:
            return rng.choice(listed, count)
        self.tree.set(everything[~valid], 0.0)
        mass = self.tree.get(listed)
        return rng.choice(listed, count, p=mass / mass.sum())

    def _weights(self, slots: np.ndarray) -> np.ndarray:
        if self.tree is None:
            return np.ones(len(slots), np.float32)
        mass = self.tree.get(slots)
        return ((mass.min() / mass) ** self.beta).astype(np.float32)

    def state_dict(self, filled: int) -> dict[str, np.ndarray | float]:
        if self.tree is None:
            return {}
        return {"priorities": self.tree.get(np.arange(filled)).copy(),
                "max_priority": self.max_priority}

    def load_state_dict(self, state: dict, filled: int) -> None:
        if self.tree is None:
            return
        priorities = state.get("priorities")
        if not isinstance(priorities, np.ndarray) or priorities.dtype != np.float64 \
                or priorities.shape != (filled,):
            raise ValueError(f"priorities: expected float64 ({filled},)")
        if filled and (not np.isfinite(priorities).all() or priorities.min() < 0):
            raise ValueError("priorities: values must be finite and >= 0")
        max_priority = state.get("max_priority")
        if not isinstance(max_priority, float) or not max_priority >= MIN_PRIORITY:
            raise ValueError(f"max_priority: expected a number >= {MIN_PRIORITY}")
        self.tree.tree[self.tree.leaves:self.tree.leaves + filled] = priorities
        self.tree.rebuild()
        self.max_priority = max_priority


def ring_put(array: np.ndarray, start: int, values: np.ndarray) -> None:
    """Write `values` into consecutive slots of a ring from `start`, wrapping at its end."""
    first = min(len(values), len(array) - start)
    array[start:start + first] = values[:first]
    array[:len(values) - first] = values[first:]


def ring_counters(slots: np.ndarray, written: int, capacity: int) -> np.ndarray:
    """The write count of the item each slot holds now: an index that goes stale when evicted."""
    return slots + capacity * ((written - 1 - slots) // capacity)


def live_slots(indices: np.ndarray, priorities: np.ndarray, written: int,
               capacity: int) -> tuple[np.ndarray, np.ndarray]:
    """Slots and priorities of the sampled indices whose items are still stored.

    An index is the write count `sample` returned; one whose item was overwritten since is
    dropped, one the table never issued is an error.
    """
    indices = np.asarray(indices)
    priorities = np.asarray(priorities)
    if indices.ndim != 1 or indices.dtype.kind not in "iu":
        raise ValueError(f"indices: expected a 1-D integer array, got {indices.dtype} "
                         f"{indices.shape}")
    if priorities.shape != indices.shape or priorities.dtype.kind not in "fiu":
        raise ValueError(f"priorities: expected {indices.shape[0]} numbers, got "
                         f"{priorities.dtype} {priorities.shape}")
    if len(indices) and (indices.min() < 0 or indices.max() >= written):
        bad = indices[(indices < 0) | (indices >= written)][0]
        raise ValueError(f"indices: {bad} was never issued (items written so far: {written})")
    if len(priorities) and (not np.isfinite(priorities).all() or priorities.min() < 0):
        raise ValueError("priorities: values must be finite and >= 0")
    live = indices >= written - capacity
    return (indices[live] % capacity).astype(np.int64), priorities[live]


def check_state_kind(state: dict, kind: str, version: int) -> None:
    """A table's state dict must name its table kind and state version."""
    if state.get("kind") != kind or state.get("version") != version:
        raise ValueError(f"state: expected a {kind} table of version {version}, got "
                         f"kind {state.get('kind')!r} version {state.get('version')!r}")


def state_shape(state: dict, key: str) -> tuple[int, ...]:
    """A shape stored in a table's state dict (a 1-D integer array), or ValueError naming it."""
    value = state.get(key)
    if not isinstance(value, np.ndarray) or value.ndim != 1:
        raise ValueError(f"state: {key!r} must be a 1-D array")
    return tuple(int(d) for d in value)


def state_value(state: dict, key: str, kind: type) -> object:
    """A scalar of a table's state dict, or ValueError naming it."""
    if key not in state:
        raise ValueError(f"state: {key!r} is missing")
    value = state[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ValueError(f"state: {key!r} must be {kind.__name__}, got {type(value).__name__}")
    return value


def state_array(state: dict, key: str, dtype: np.dtype | type | str,
                shape: tuple[int, ...]) -> np.ndarray:
    """An array of a table's state dict with exactly this dtype and shape, or ValueError."""
    value = state.get(key)
    if not isinstance(value, np.ndarray):
        raise ValueError(f"state: {key!r} must be an array, got {type(value).__name__}")
    if np.dtype(dtype) != value.dtype and not (np.dtype(dtype).kind == "U" == value.dtype.kind):
        raise ValueError(f"state: {key!r} must be {np.dtype(dtype)}, got {value.dtype}")
    if value.shape != shape:
        raise ValueError(f"state: {key!r} must have shape {shape}, got {value.shape}")
    return value
