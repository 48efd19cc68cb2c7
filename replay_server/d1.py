"""D1, the controller's replay memory: each frame stored once in a ring, stacks rebuilt on sampling.

The layout follows Dopamine's circular buffer, adapted to segments of many actors arriving
interleaved. Slot i holds one frame f_j of some episode and, when j >= 1, the step that ended at
it (action, goal, rewards, flags of step j-1). Beside each slot:

- `prev`: the slot of f_{j-1} of the same episode (f_0 points to itself, which repeats f_0 below
  the episode's start as the environment does at reset). Following `prev` `stack` times from a
  transition's slot gives the frames of s and s'; stacks so never cross episodes or actors.
- `oldest`: the write count of the oldest frame that transition needs, f_{max(0, j - stack)}.
  Frames are overwritten in write order, so a transition is intact exactly while that frame is:
  `oldest >= written - capacity`. Checking one number per candidate keeps sampling vectorised.
- `dependents`: how many intact transitions have this slot's frame as their oldest, so the
  count of sampleable transitions stays exact as frames are overwritten.
- `generation`: the write count of the frame the slot holds, -1 while it is rewritten, so that
  a learner gathering frames from a shared copy of the ring sees an overwrite that raced it.
- `following`: the write count of f_{j+1} of the same episode once it is stored, else -1, so
  that a window of `n_step` steps can be walked forward from a sampled step (Dopamine's
  update horizon): the return discounted over the window and the state at its end. Its frames
  are newer than the step's, so they are intact while the step is.

That is 39 bytes beside each 84x84 frame (7056 bytes); the prioritized sampler adds a float64
sum tree (about 16 bytes a slot). The frames and generations may live in a file a learner maps
(`place`, `shared_tables.py`). A sampled batch carries each frame once with the indices that
make its stacks (`D1Batch`), or, for a learner that gathers them itself, where they lie
(`sample_refs`). Segments come from the codec, which checked their arrays; what
this table checks are its own invariants: episodes continue where they stopped, and a segment
fits the ring. It is not thread-safe: the server serialises access.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from hdqn.common.transport.messages import D1Batch, D1Segment, D1Step, FrameRefs, columns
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
# A step's columns as stored: its numbers one array each, its booleans bits of `flags` beside a
# first bit saying the slot holds a step at all (its frame ends one).
_HAS_STEP = 1
_VALUES = tuple(spec for spec in columns(D1Step) if spec.dtype != "bool")
_BITS = {spec.name: 2 << i for i, spec in enumerate(s for s in columns(D1Step)
                                                    if s.dtype == "bool")}
_ALL_FLAGS = _HAS_STEP | sum(_BITS.values())

EpisodeKey = tuple[str, int]


@dataclass
class _OpenEpisode:
    next_step: int
    recent: np.ndarray  # write counts of its last min(next_step + 1, stack) frames, oldest first


class D1Table:
    """Controller transitions (s, a, g, r, s', done) of many actors, frames stored once.

    An episode's frames are f_0, f_1, ...; step t goes from f_t to f_{t+1}; s_t stacks
    f_{t-3}..f_t with f_0 repeated below 0. A segment with `first_step` k and n steps carries
    f_{k+1}..f_{k+n}, preceded by f_0 when k is 0. At most `max_open_episodes` unfinished
    episodes (and as many finished ones, to reject their duplicates) are remembered; the least
    recently extended is forgotten first.
    """

    def __init__(self, capacity: int, frame_shape: tuple[int, ...] = (84, 84), stack: int = 4,
                 sampler: str = "uniform", alpha: float = 0.6, beta: float = 0.4,
                 max_open_episodes: int = 4096, n_step: int = 1, gamma: float = 1.0) -> None:
        for name, value, lo, hi in (("capacity", capacity, 2, 2**31 - 1), ("stack", stack, 1, 64),
                                    ("max_open_episodes", max_open_episodes, 1, 2**31 - 1)):
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise ValueError(f"{name}: expected an integer in {lo}..{hi}, got {value!r}")
        frame_shape = tuple(frame_shape)
        if not frame_shape or not all(isinstance(d, int) and d > 0 for d in frame_shape):
            raise ValueError(f"frame_shape: expected positive integers, got {frame_shape!r}")
        self.capacity = capacity
        self.frame_shape = frame_shape
        self.stack = stack
        self.max_open_episodes = max_open_episodes
        self._sampler = SlotSampler(capacity, sampler, alpha, beta)
        self._frames = np.zeros((capacity, *frame_shape), np.uint8)
        self._generation = np.zeros(capacity, np.int64)  # slots never written are never sampled
        self._prev = np.zeros(capacity, np.int32)
        self._following = np.full(capacity, -1, np.int64)
        self._oldest = np.zeros(capacity, np.int64)
        self._dependents = np.zeros(capacity, np.uint8)
        self._values = {spec.name: np.zeros(capacity, spec.dtype) for spec in _VALUES}
        self._flags = np.zeros(capacity, np.uint8)
        self._written = 0  # frames ever written: the next frame's write count
        self._valid = 0  # sampleable transitions
        self._open: OrderedDict[EpisodeKey, _OpenEpisode] = OrderedDict()
        self._ended: OrderedDict[EpisodeKey, None] = OrderedDict()
        self.set_window(n_step, gamma)

    def set_window(self, n_step: int, gamma: float) -> None:
        """Sample windows of up to `n_step` steps, their extrinsic rewards discounted by `gamma`
        (a table's storage does not depend on them, so a restored table takes the run's)."""
        if not isinstance(n_step, int) or isinstance(n_step, bool) or not 1 <= n_step <= 256:
            raise ValueError(f"n_step: expected an integer in 1..256, got {n_step!r}")
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma: expected a value in [0, 1], got {gamma!r}")
        self.n_step, self.gamma = n_step, float(gamma)

    def __len__(self) -> int:
        return self._valid

    @property
    def sampler(self) -> str:
        return self._sampler.kind

    @property
    def nbytes(self) -> int:
        arrays = (self._frames, self._generation, self._prev, self._following, self._oldest,
                  self._dependents, self._flags, *self._values.values())
        return sum(a.nbytes for a in arrays) + self._sampler.nbytes

    @property
    def _filled(self) -> int:
        return min(self._written, self.capacity)

    def add(self, segment: D1Segment) -> int:
        """Store one segment and return its number of steps; ValueError stores nothing."""
        key = (segment.sender.id, segment.episode)
        first_step, n = segment.first_step, segment.n_steps
        count = n + 1 if first_step == 0 else n
        try:
            if count > self.capacity:
                raise ValueError(f"{count} frames do not fit a ring of {self.capacity}")
            known = self._continued_frames(key, first_step)
        except ValueError as error:
            raise ValueError(f"segment of actor {key[0]!r} episode {key[1]} at step "
                             f"{first_step}: {error}") from None

        written, capacity = self._written, self.capacity
        first_index = first_step + 1 if first_step else 0  # episode index of the first new frame
        base = first_index - len(known)  # episode index of chain[0]
        counters = written + np.arange(count, dtype=np.int64)
        chain = np.concatenate([known, counters])
        index = first_index + np.arange(count)
        prev = chain[np.maximum(index - 1, 0) - base]
        oldest = chain[np.maximum(index - self.stack, 0) - base]
        floor = max(0, written + count - capacity)

        # Transitions whose oldest frame is about to be overwritten stop being sampleable.
        slots = counters % capacity
        self._valid -= int(self._dependents[slots].sum())
        self._dependents[slots] = 0

        start = written % capacity
        pad = count - n
        flags = np.zeros(count, np.uint8)
        flags[pad:] = _HAS_STEP
        for name, bit in _BITS.items():
            flags[pad:] |= getattr(segment, name) * np.uint8(bit)
        ring_put(self._generation, start, np.full(count, -1, np.int64))  # before the frames
        ring_put(self._frames, start, segment.frames)
        ring_put(self._generation, start, counters)  # after them: the slots are whole again
        ring_put(self._prev, start, (prev % capacity).astype(np.int32))
        # Each new frame but f_0 follows its predecessor: one written just before it in this
        # segment, or the episode's last stored one while that is still in the ring.
        following = np.full(count, -1, np.int64)
        following[:-1] = counters[1:]
        ring_put(self._following, start, following)
        if first_step and known[-1] >= written + count - capacity:
            self._following[known[-1] % capacity] = counters[0]
        ring_put(self._oldest, start, oldest)
        ring_put(self._flags, start, flags)
        for name, column in self._values.items():
            ring_put(column, start, np.concatenate([np.zeros(pad, column.dtype),
                                                    getattr(segment, name)]))

        intact = (flags != 0) & (oldest >= floor)
        self._valid += int(intact.sum())
        np.add.at(self._dependents, oldest[intact] % capacity, 1)
        self._sampler.on_write(slots, intact)
        self._written = written + count
        self._remember(key, first_step + n, chain, segment.episode_end)
        return n

    def _continued_frames(self, key: EpisodeKey, first_step: int) -> np.ndarray:
        """Write counts of the stored frames a segment at `first_step` builds on, or ValueError."""
        open_episode = self._open.get(key)
        if first_step == 0:
            if open_episode is not None:
                raise ValueError(f"the episode already started: step 0 is a duplicate (next "
                                 f"expected step {open_episode.next_step})")
            if key in self._ended:
                raise ValueError("the episode already ended")
            return np.empty(0, np.int64)
        if open_episode is None:
            if key in self._ended:
                raise ValueError("the episode already ended")
            raise ValueError("the episode is unknown: an episode starts with a segment at "
                             "step 0 carrying f_0 (or it was forgotten)")
        expected = open_episode.next_step
        if first_step > expected:
            raise ValueError(f"expected step {expected}: steps {expected}..{first_step - 1} "
                             "are missing")
        if first_step < expected:
            raise ValueError(f"expected step {expected}: steps {first_step}..{expected - 1} "
                             "were already stored")
        return open_episode.recent

    def _remember(self, key: EpisodeKey, next_step: int, chain: np.ndarray, ended: bool) -> None:
        if ended:
            self._open.pop(key, None)
            self._ended[key] = None
            if len(self._ended) > self.max_open_episodes:
                self._ended.popitem(last=False)
            return
        recent = chain[-min(next_step + 1, self.stack):].copy()
        self._open[key] = _OpenEpisode(next_step, recent)
        self._open.move_to_end(key)
        if len(self._open) > self.max_open_episodes:
            self._open.popitem(last=False)

    def _stored_columns(self) -> dict[str, np.ndarray]:
        """The per-slot arrays a snapshot holds beside the frames."""
        return {"prev": self._prev, "oldest": self._oldest, **self._values, "flags": self._flags}

    def _is_valid(self, slots: np.ndarray, margin: int = 0) -> np.ndarray:
        """Intact, and with no frame among the `margin` writes the ring overwrites next."""
        floor = self._written - self.capacity + margin
        return ((self._flags[slots] & _HAS_STEP) != 0) & (self._oldest[slots] >= floor)

    def sample(self, batch_size: int, rng: np.random.Generator) -> D1Batch:
        """A minibatch: each frame its stacks need once, and per transition the frames of s and
        s' (oldest first), the step's data, `indices` for `update_priorities` and importance
        `weights`."""
        refs, items, _ = self.sample_refs(batch_size, rng)
        return D1Batch(frames=gather("d1", {"frames": self._frames}, refs.slots), **items)

    def sample_refs(self, batch_size: int, rng: np.random.Generator, count: int = 1,
                    margin: int = 0) -> tuple[FrameRefs, dict[str, np.ndarray], np.ndarray]:
        """What `count` calls of `sample` draw, one after another, their frames left where they
        are: the slots of each batch's distinct frames with their generations, every other
        column of the batches joined, and how many of the slots are each batch's.

        The draws are those of `count` separate calls; the stacks, frames and columns of all
        batches are found at once, which is most of the cost of a small batch. With a
        `margin`, no transition is drawn that has a frame among the next `margin` writes, so
        a learner that gathers the frames fewer writes later finds them intact.
        """
        if self._valid == 0:
            raise ValueError("d1 holds no sampleable transition yet")
        if not 0 <= margin <= self.capacity // 2:
            raise ValueError(f"margin: expected 0..{self.capacity // 2}, got {margin}")
        drawable = functools.partial(self._is_valid, margin=margin)
        drawn = [self._sampler.draw(batch_size, rng, self._filled, self._valid, drawable)
                 for _ in range(count)]
        slots, weights = (np.concatenate(column) for column in zip(*drawn, strict=True))
        flags = self._flags[slots]
        values = {name: column[slots] for name, column in self._values.items()}
        ends, window = self._windows(slots)
        one_step = self.n_step == 1  # s' is the step's own frame: one chain holds s and s'
        chain = self._stacks_ending(slots, self.stack + 1) if one_step else np.concatenate(
            [self._stacks_ending(self._prev[slots], self.stack),
             self._stacks_ending(ends, self.stack)], axis=1)
        unique, rows, counts = _distinct_per_batch(chain, count, self.capacity)
        states = (rows[:, :-1], rows[:, 1:]) if one_step else \
            (rows[:, :self.stack], rows[:, self.stack:])
        refs = FrameRefs(slots=unique, generations=self._generation[unique])
        return refs, {
            "state": states[0], "next_state": states[1], **values,
            **{name: (flags & bit) != 0 for name, bit in _BITS.items()}, **window,
            "indices": ring_counters(slots, self._written, self.capacity), "weights": weights,
        }, counts

    def _stacks_ending(self, slots: np.ndarray, length: int) -> np.ndarray:
        """(B, length) slots of the frames up to each of `slots`, oldest first."""
        columns = [slots]
        for _ in range(length - 1):
            columns.append(self._prev[columns[-1]])
        return np.stack(columns[::-1], axis=1)

    def _windows(self, slots: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Each sampled step's window forward: up to n_step steps, stopping after a terminal
        one and where the episode's stored steps end (truncated, or not yet arrived: the
        window is shorter and bootstraps from its last frame). The slots of the windows'
        last frames, and per window its length, discounted extrinsic return and terminal."""
        terminal_bit = _BITS["terminal"]
        extrinsic = self._values["extrinsic"]
        ends = slots.copy()
        horizon = np.ones(len(slots), np.int32)
        returns = extrinsic[slots].astype(np.float64)
        going = (self._flags[slots] & terminal_bit) == 0
        floor = self._written - self.capacity
        for hop in range(1, self.n_step):
            following = self._following[ends]
            going &= following >= max(floor, 0)
            if not going.any():
                break
            ends = np.where(going, following % self.capacity, ends)
            horizon += going
            returns += np.where(going, self.gamma ** hop * extrinsic[ends].astype(np.float64), 0.0)
            going &= (self._flags[ends] & terminal_bit) == 0
        return ends, {"horizon": horizon, "window_return": returns.astype(np.float32),
                      "window_terminal": (self._flags[ends] & terminal_bit) != 0}

    def place(self, arrays: dict[str, np.ndarray]) -> None:
        """Keep the frames and generations in these arrays from now on (a shared table file's,
        of this capacity and frame shape), what is stored copied over."""
        filled = self._filled
        for name, kept in (("frames", self._frames), ("generation", self._generation)):
            if arrays[name].shape != kept.shape or arrays[name].dtype != kept.dtype:
                raise ValueError(f"{name}: expected {kept.dtype} {kept.shape}, got "
                                 f"{arrays[name].dtype} {arrays[name].shape}")
            arrays[name][:filled] = kept[:filled]
        self._frames, self._generation = arrays["frames"], arrays["generation"]

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray) -> None:
        """New priorities for sampled items (prioritized only); overwritten items are skipped."""
        if not self._sampler.prioritized:
            raise ValueError("d1 samples uniformly: it keeps no priorities to update")
        slots, priorities = live_slots(indices, priorities, self._written, self.capacity)
        intact = self._is_valid(slots)
        self._sampler.update(slots[intact], priorities[intact])

    def state_dict(self) -> dict[str, np.ndarray | int | float | str]:
        """Everything needed to rebuild the table; `frames` is a view, so save it before the
        table changes again (the other arrays are copies)."""
        filled = self._filled
        episodes = list(self._open.items())
        recent = np.full((len(episodes), self.stack), -1, np.int64)
        for row, (_, episode) in enumerate(episodes):
            recent[row, :len(episode.recent)] = episode.recent
        state: dict[str, np.ndarray | int | float | str] = {
            "kind": "d1", "version": _STATE_VERSION, "capacity": self.capacity,
            "frame_shape": np.array(self.frame_shape, np.int64), "stack": self.stack,
            "sampler": self.sampler, "alpha": self._sampler.alpha, "beta": self._sampler.beta,
            "max_open_episodes": self.max_open_episodes, "written": self._written,
            "frames": self._frames[:filled],
        }
        for name, column in self._stored_columns().items():
            state[name] = column[:filled].copy()
        state["open_actor"] = np.array([actor for (actor, _), _ in episodes], dtype=str)
        state["open_episode"] = np.array([ep for (_, ep), _ in episodes], np.int64)
        state["open_next_step"] = np.array([e.next_step for _, e in episodes], np.int64)
        state["open_recent"] = recent
        state["ended_actor"] = np.array([actor for actor, _ in self._ended], dtype=str)
        state["ended_episode"] = np.array([ep for _, ep in self._ended], np.int64)
        state.update(self._sampler.state_dict(filled))
        return state

    @classmethod
    def from_state_dict(cls, state: dict) -> D1Table:
        """The table `state_dict` described; ValueError says what does not fit."""
        check_state_kind(state, "d1", _STATE_VERSION)
        capacity = state_value(state, "capacity", int)
        stack = state_value(state, "stack", int)
        table = cls(capacity, state_shape(state, "frame_shape"), stack,
                    state_value(state, "sampler", str), state_value(state, "alpha", float),
                    state_value(state, "beta", float),
                    state_value(state, "max_open_episodes", int))
        written = state_value(state, "written", int)
        if written < 0:
            raise ValueError(f"state: 'written' must be >= 0, got {written}")
        filled = min(written, capacity)
        frames = state_array(state, "frames", np.uint8, (filled, *table.frame_shape))
        stored = table._stored_columns()
        loaded = {name: state_array(state, name, column.dtype, (filled,))
                  for name, column in stored.items()}
        if filled and (loaded["prev"].min() < 0 or loaded["prev"].max() >= filled
                       or loaded["oldest"].min() < 0 or loaded["oldest"].max() >= written
                       or loaded["flags"].max() > _ALL_FLAGS):
            raise ValueError("state: prev, oldest or flags hold values out of range")
        for spec in _VALUES:
            problem = spec.violation(loaded[spec.name], {})
            if problem:
                raise ValueError(f"state: {problem}")
        if filled == capacity and frames.flags.c_contiguous and frames.flags.writeable:
            table._frames = frames  # adopt the loaded array: a full D1 is gigabytes
        else:
            table._frames[:filled] = frames
        for name, values in loaded.items():
            stored[name][:filled] = values
        table._written = written
        table._generation[:filled] = ring_counters(np.arange(filled), written, capacity)
        intact = table._is_valid(np.arange(filled))
        # The forward links, from the backward ones: an intact step's frames are all stored, so
        # its predecessor's slot holds its predecessor; every window from an intact step passes
        # only through intact steps.
        steps = np.flatnonzero(intact)
        table._following[table._prev[steps]] = table._generation[steps]
        dependents = np.bincount(table._oldest[:filled][intact] % capacity, minlength=capacity)
        if dependents.max(initial=0) > stack:
            raise ValueError("state: more transitions share an oldest frame than a stack allows")
        table._dependents[:] = dependents
        table._valid = int(intact.sum())
        table._load_episodes(state, written)
        table._sampler.load_state_dict(state, filled)
        return table

    def _load_episodes(self, state: dict, written: int) -> None:
        opened, ended = (len(state[key]) if isinstance(state.get(key), np.ndarray)
                         and state[key].ndim == 1 else -1 for key in ("open_actor", "ended_actor"))
        if opened < 0 or ended < 0:
            raise ValueError("state: 'open_actor' and 'ended_actor' must be 1-D arrays")
        if opened > self.max_open_episodes or ended > self.max_open_episodes:
            raise ValueError("state: more episodes than max_open_episodes")
        actors = state_array(state, "open_actor", str, (opened,))
        episodes = state_array(state, "open_episode", np.int64, (opened,))
        next_steps = state_array(state, "open_next_step", np.int64, (opened,))
        recent = state_array(state, "open_recent", np.int64, (opened, self.stack))
        rows = zip(actors, episodes, next_steps, recent, strict=True)
        for actor, episode, next_step, row in rows:
            known = min(int(next_step) + 1, self.stack)
            if next_step < 1 or (row[:known] < 0).any() or (row[:known] >= written).any() \
                    or (row[known:] != -1).any():
                raise ValueError(f"state: open episode {actor!r}/{episode} is inconsistent")
            self._open[(str(actor), int(episode))] = _OpenEpisode(int(next_step),
                                                                  row[:known].copy())
        ended_actors = state_array(state, "ended_actor", str, (ended,))
        ended_episodes = state_array(state, "ended_episode", np.int64, (ended,))
        for actor, episode in zip(ended_actors, ended_episodes, strict=True):
            self._ended[(str(actor), int(episode))] = None


def _distinct_per_batch(chain: np.ndarray, count: int, capacity: int,
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each batch's distinct slots (sorted, batch after batch), the rows of `chain` (transitions
    by stack slots, `count` batches one after another) as indices into its batch's own slots,
    and how many distinct slots each batch has: one sort for all batches, each slot keyed by
    its batch."""
    per_batch = len(chain) // count
    batch_of = np.arange(count, dtype=np.int64).repeat(per_batch)[:, None]
    unique, rows = np.unique(chain + batch_of * capacity, return_inverse=True)
    owner = unique // capacity
    counts = np.bincount(owner, minlength=count).astype(np.int64)
    first = np.cumsum(counts) - counts  # where each batch's slots start
    rows = rows.reshape(chain.shape) - first[batch_of]
    return unique - owner * capacity, rows.astype(np.int32), counts
