"""D2, the meta-controller's replay memory: whole option transitions in a FIFO ring.

D2 keeps its own start and end stacks rather than pointing into D1's frames, because a meta
transition outlives the frames of D1 (the paper's D2 holds 5e4 options, D1 1e6 steps). The
arrays are allocated zeroed, so memory pages are only touched as the ring fills; the stacks and
each slot's generation (its item's write count, -1 while it is rewritten) may instead live in
a file a learner maps (`place`, `shared_tables.py`). It stores the `D2Transitions` the codec
checked and answers with a `D2Batch`, or with where its stacks lie (`sample_refs`). Not
thread-safe: the server serialises access.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hdqn.common.transport.messages import D2Batch, D2Transitions, FrameRefs, columns
from hdqn.common.transport.shared_tables import gather
from hdqn.replay_server.sampling import (
    SlotSampler,
    check_state_kind,
    live_slots,
    ring_counters,
    ring_put,
    state_array,
    state_shape,
    state_value,
)

_STATE_VERSION = 2
_COLUMNS = columns(D2Transitions)  # a meta step is stored as it arrives


class D2Table:
    """Meta transitions (start_state, goal, extrinsic_return, end_state, terminal, steps,
    next_goals); the oldest is evicted first."""

    def __init__(self, capacity: int, stack_shape: tuple[int, ...] = (4, 84, 84),
                 n_goals: int = 6, sampler: str = "uniform", alpha: float = 0.6,
                 beta: float = 0.4) -> None:
        if not isinstance(capacity, int) or isinstance(capacity, bool) \
                or not 1 <= capacity < 2**31:
            raise ValueError(f"capacity: expected a positive integer, got {capacity!r}")
        stack_shape = tuple(stack_shape)
        if not stack_shape or not all(isinstance(d, int) and d > 0 for d in stack_shape):
            raise ValueError(f"stack_shape: expected positive integers, got {stack_shape!r}")
        self.capacity = capacity
        self.stack_shape = stack_shape
        self.n_goals = n_goals
        self._sampler = SlotSampler(capacity, sampler, alpha, beta)
        dims = {"state": stack_shape, "n_goals": (n_goals,)}
        self._columns = {spec.name: np.zeros((capacity, *spec.item_shape(dims)), spec.dtype)
                         for spec in _COLUMNS}
        self._generation = np.zeros(capacity, np.int64)  # slots never written are never sampled
        self._written = 0

    def __len__(self) -> int:
        return min(self._written, self.capacity)

    @property
    def sampler(self) -> str:
        return self._sampler.kind

    @property
    def nbytes(self) -> int:
        return sum(c.nbytes for c in self._columns.values()) + self._generation.nbytes \
            + self._sampler.nbytes

    def add(self, transitions: D2Transitions) -> int:
        """Store the transitions and return how many; ValueError stores nothing."""
        n = len(transitions)
        if n > self.capacity:
            raise ValueError(f"d2 transitions: {n} do not fit a table of {self.capacity}")
        start = self._written % self.capacity
        ring_put(self._generation, start, np.full(n, -1, np.int64))  # before the stacks
        for name, column in self._columns.items():
            ring_put(column, start, getattr(transitions, name))
        ring_put(self._generation, start, self._written + np.arange(n, dtype=np.int64))
        slots = (start + np.arange(n)) % self.capacity
        self._sampler.on_write(slots, np.ones(n, np.bool_))
        self._written += n
        return n

    def _drawable(self, margin: int) -> Callable[[np.ndarray], np.ndarray]:
        """Not among the `margin` items the ring overwrites next."""
        floor = self._written - self.capacity + margin
        return lambda slots: self._generation[slots] >= floor

    def sample(self, batch_size: int, rng: np.random.Generator) -> D2Batch:
        """A minibatch of stored transitions with `indices` and importance `weights`; its
        frames are the start stacks, then the end stacks."""
        refs, items, _ = self.sample_refs(batch_size, rng)
        return D2Batch(frames=gather("d2", self._columns, refs.slots), **items)

    def sample_refs(self, batch_size: int, rng: np.random.Generator, count: int = 1,
                    margin: int = 0) -> tuple[FrameRefs, dict[str, np.ndarray], np.ndarray]:
        """What `count` calls of `sample` draw, one after another, their stacks left where
        they are: the items' slots with their generations, every other column of the batches
        joined (each batch's state rows index its own frames), and each batch's slot count;
        none of the next `margin` items to be overwritten (see `D1Table.sample_refs`)."""
        if self._written == 0:
            raise ValueError("d2 holds no transition yet")
        if not 0 <= margin <= self.capacity // 2:
            raise ValueError(f"margin: expected 0..{self.capacity // 2}, got {margin}")
        drawable = self._drawable(margin)
        drawn = [self._sampler.draw(batch_size, rng, len(self), len(self), drawable)
                 for _ in range(count)]
        slots, weights = (np.concatenate(column) for column in zip(*drawn, strict=True))
        stack = self.stack_shape[0]
        per_table = np.tile(np.arange(batch_size * stack, dtype=np.int32).reshape(
            batch_size, stack), (count, 1))
        slots = slots.astype(np.int64)
        refs = FrameRefs(slots=slots, generations=self._generation[slots])
        return refs, {
            "start_state": per_table, "end_state": per_table + batch_size * stack,
            **{name: column[slots] for name, column in self._columns.items()
               if name not in ("start_state", "end_state")},
            "indices": ring_counters(slots, self._written, self.capacity), "weights": weights,
        }, np.full(count, batch_size, np.int64)

    def place(self, arrays: dict[str, np.ndarray]) -> None:
        """Keep the stacks and generations in these arrays from now on (a shared table file's,
        of this capacity and stack shape), what is stored copied over."""
        filled = len(self)
        kept = {"start_state": self._columns["start_state"],
                "end_state": self._columns["end_state"], "generation": self._generation}
        for name, array in kept.items():
            if arrays[name].shape != array.shape or arrays[name].dtype != array.dtype:
                raise ValueError(f"{name}: expected {array.dtype} {array.shape}, got "
                                 f"{arrays[name].dtype} {arrays[name].shape}")
            arrays[name][:filled] = array[:filled]
        self._generation = arrays["generation"]
        self._columns["start_state"] = arrays["start_state"]
        self._columns["end_state"] = arrays["end_state"]

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities for sampled items (prioritized only); overwritten items are skipped."""
        if not self._sampler.prioritized:
            raise ValueError("d2 samples uniformly: it keeps no priorities to update")
        self._sampler.update(*live_slots(indices, priorities, self._written, self.capacity))

    def state_dict(self) -> dict[str, np.ndarray | int | float | str]:
        """Everything needed to rebuild the table; the stacks are views, so save them before
        the table changes again."""
        filled = len(self)
        state: dict[str, np.ndarray | int | float | str] = {
            "kind": "d2", "version": _STATE_VERSION, "capacity": self.capacity,
            "stack_shape": np.array(self.stack_shape, np.int64), "n_goals": self.n_goals,
            "sampler": self.sampler,
            "alpha": self._sampler.alpha, "beta": self._sampler.beta, "written": self._written,
        }
        for name, stored in self._columns.items():
            column = stored[:filled]
            state[name] = column if column.ndim > 1 else column.copy()
        state.update(self._sampler.state_dict(filled))
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> D2Table:
        """The table `state_dict` described; ValueError says what does not fit."""
        check_state_kind(state, "d2", _STATE_VERSION)
        table = cls(state_value(state, "capacity", int), state_shape(state, "stack_shape"),
                    state_value(state, "n_goals", int), state_value(state, "sampler", str),
                    state_value(state, "alpha", float),
                    state_value(state, "beta", float))
        written = state_value(state, "written", int)
        if written < 0:
            raise ValueError(f"state: 'written' must be >= 0, got {written}")
        filled = min(written, table.capacity)
        for spec in _COLUMNS:
            column = table._columns[spec.name]
            values = state_array(state, spec.name, column.dtype, (filled, *column.shape[1:]))
            problem = spec.violation(values, {"n_goals": table.n_goals})
            if problem:
                raise ValueError(f"state: {problem}")
            if filled == table.capacity and values.ndim > 1 and values.flags.c_contiguous \
                    and values.flags.writeable:
                table._columns[spec.name] = values  # adopt the loaded stacks: no second copy
            else:
                column[:filled] = values
        table._written = written
        table._generation[:filled] = ring_counters(np.arange(filled), written, table.capacity)
        table._sampler.load_state_dict(state, filled)
        return table
