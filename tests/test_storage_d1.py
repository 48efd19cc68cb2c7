"""D1 storage: stacks rebuilt from a ring of frames equal the naive stacks of the frames sent.

A reference model keeps every episode's frames as sent and builds s_t and s'_t by plain
indexing with f_0 repeated below 0; it knows nothing of the ring. A step's window of n steps
(n-step targets) is walked the same way: forward over the steps sent, stopping after a terminal
one, its return summed step by step. It also tracks which
transitions are still whole after the ring wrapped (all their frames not yet overwritten), so
the table must sample exactly those and nothing else. A batch carries each frame once: the
stacks it indexes must equal the naive stacks bit for bit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hdqn.common.transport.messages import D1Batch, D1Segment, Sender, stacks
from hdqn.replay_server.d1 import D1Table

STACK = 4
SMALL = (2, 4)  # 8 bytes: room for a unique 64-bit frame id


@dataclass
class Episode:
    actor: str
    episode: int
    length: int  # steps it will have
    frames: list = field(default_factory=list)
    counters: list = field(default_factory=list)  # write count of each frame, as the ring sees it
    steps: dict = field(default_factory=lambda: {k: [] for k in STEP_FIELDS})

    @property
    def sent(self) -> int:
        return len(self.steps["action"])


STEP_FIELDS = ("action", "goal", "intrinsic", "extrinsic", "goal_reached", "terminal")


class Reference:
    """What D1 should hold, built without any of its machinery."""

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], seed: int) -> None:
        self.capacity = capacity
        self.frame_shape = frame_shape
        self.rng = np.random.default_rng(seed)
        self.written = 0
        self.by_counter: dict[int, tuple[Episode, int]] = {}  # counter -> (episode, frame index)
        self.serial = 0

    def new_frame(self) -> np.ndarray:
        self.serial += 1
        if self.frame_shape == SMALL:
            return np.frombuffer(np.uint64(self.serial).tobytes(), np.uint8).reshape(SMALL).copy()
        return self.rng.integers(0, 256, self.frame_shape, dtype=np.uint8)

    def segment(self, ep: Episode, n: int) -> D1Segment:
        """The next n steps of `ep` (not yet recorded)."""
        first_step = ep.sent
        count = n + 1 if first_step == 0 else n
        rng = self.rng
        return D1Segment(
            sender=Sender("r", "actor", ep.actor), episode=ep.episode, first_step=first_step,
            frames=np.stack([self.new_frame() for _ in range(count)]),
            action=rng.integers(0, 18, n).astype(np.uint8),
            goal=rng.integers(0, 6, n).astype(np.uint8),
            intrinsic=rng.normal(size=n).astype(np.float32),
            extrinsic=rng.normal(size=n).astype(np.float32),
            goal_reached=rng.random(n) < 0.2, terminal=rng.random(n) < 0.1,
            episode_end=first_step + n == ep.length)

    def record(self, ep: Episode, seg: D1Segment) -> None:
        for frame in seg.frames:
            self.by_counter[self.written] = (ep, len(ep.frames))
            ep.frames.append(frame)
            ep.counters.append(self.written)
            self.written += 1
        for name in STEP_FIELDS:
            ep.steps[name].extend(getattr(seg, name))
        for stale in [c for c in self.by_counter if c < self.written - self.capacity]:
            del self.by_counter[stale]

    def whole(self) -> set[int]:
        """Counters of the stored transitions none of whose frames were overwritten."""
        floor = self.written - self.capacity
        return {c for c, (ep, j) in self.by_counter.items()
                if j >= 1 and ep.counters[max(0, j - STACK)] >= floor}

    def expected(self, counter: int, n_step: int = 1, gamma: float = 1.0) -> dict:
        ep, j = self.by_counter[counter]
        t = j - 1
        frame = lambda i: ep.frames[max(0, i)]  # noqa: E731 - f_0 repeated below the start
        step = {name: ep.steps[name][t] for name in STEP_FIELDS}
        horizon, window_return = 0, 0.0
        while True:
            window_return += gamma ** horizon * float(ep.steps["extrinsic"][t + horizon])
            horizon += 1
            if ep.steps["terminal"][t + horizon - 1] or horizon == n_step \
                    or t + horizon == ep.sent:
                break
        end = t + horizon  # the window's last frame
        return {
            "state": np.stack([frame(t - 3 + i) for i in range(STACK)]),
            "next_state": np.stack([frame(end - 3 + i) for i in range(STACK)]),
            **step, "done": step["goal_reached"] or step["terminal"], "horizon": horizon,
            "window_return": window_return,
            "window_terminal": ep.steps["terminal"][end - 1],
        }


def send(table: D1Table, ref: Reference, ep: Episode, n: int) -> None:
    seg = ref.segment(ep, n)
    assert table.add(seg) == n
    ref.record(ep, seg)


def columns(batch: D1Batch) -> dict[str, np.ndarray]:
    """The batch with its stacks rebuilt, as the learner rebuilds them."""
    return {"state": stacks(batch.frames, batch.state),
            "next_state": stacks(batch.frames, batch.next_state), "done": batch.done,
            **{name: getattr(batch, name) for name in (*STEP_FIELDS, *WINDOW_FIELDS)}}


WINDOW_FIELDS = ("horizon", "window_return", "window_terminal")


def assert_batch_matches(batch: D1Batch, ref: Reference, n_step: int = 1,
                         gamma: float = 1.0) -> None:
    whole = ref.whole()
    indices = batch.indices
    rebuilt = columns(batch)
    assert len(np.unique(batch.frames.reshape(len(batch.frames), -1), axis=0)) \
        == len(batch.frames), "each frame of a batch is sent once"
    for counter in np.unique(indices).tolist():
        assert counter in whole, f"sampled {counter}, which is not a whole transition"
        rows = indices == counter
        for name, value in ref.expected(counter, n_step, gamma).items():
            same = np.isclose(rebuilt[name][rows], value, rtol=1e-6, atol=1e-7) \
                if name == "window_return" else rebuilt[name][rows] == value
            assert same.all(), (name, counter)


def check_table(table: D1Table, ref: Reference, rng: np.random.Generator,
                coverage: bool = True) -> None:
    whole = ref.whole()
    assert len(table) == len(whole)
    if not whole:
        with pytest.raises(ValueError, match="no sampleable transition"):
            table.sample(4, rng)
        return
    big = table.sample(40 * len(whole), rng)  # small tables: draws from the listed valid slots
    assert big.state.shape == (40 * len(whole), STACK) and big.frames.dtype == np.uint8
    assert big.frames.shape[1:] == ref.frame_shape and big.done.dtype == np.bool_
    if coverage:
        assert set(big.indices.tolist()) == whole
    window = (table.n_step, table.gamma)
    assert_batch_matches(big, ref, *window)
    for _ in range(3):  # small batches: rejection of invalid candidate slots
        assert_batch_matches(table.sample(3, rng), ref, *window)


@st.composite
def programs(draw):
    """A capacity, episodes of several actors, and the interleaved order of their segments."""
    capacity = draw(st.integers(6, 48))
    episodes = [Episode(draw(st.sampled_from("abc")), number, draw(st.integers(1, 14)))
                for number in range(draw(st.integers(1, 5)))]
    left = {i: ep.length for i, ep in enumerate(episodes)}
    order = []
    while left:
        i = draw(st.sampled_from(sorted(left)))
        n = draw(st.integers(1, min(5, left[i])))
        order.append((i, n))
        left[i] -= n
        if not left[i]:
            del left[i]
    return capacity, episodes, order


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(programs(), st.integers(0, 2**32 - 1))
def test_interleaved_actors_across_wraparound_sample_the_naive_stacks(program, seed):
    capacity, episodes, order = program
    table = D1Table(capacity, frame_shape=SMALL)
    ref = Reference(capacity, SMALL, seed)
    rng = np.random.default_rng(seed)
    for i, n in order:
        send(table, ref, episodes[i], n)
        check_table(table, ref, rng)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(programs(), st.integers(2, 6), st.integers(0, 2**32 - 1))
def test_n_step_windows_walk_each_episode_forward_and_survive_a_snapshot(program, n_step, seed):
    """Each sampled step's window: its next steps as sent, never another actor's or episode's,
    ending after a terminal step, at the last step sent so far or at n_step; the same after
    the table is rebuilt from its snapshot (whose forward links are rebuilt from the backward
    ones)."""
    capacity, episodes, order = program
    table = D1Table(capacity, frame_shape=SMALL, n_step=n_step, gamma=0.9)
    ref = Reference(capacity, SMALL, seed)
    rng = np.random.default_rng(seed)
    for i, n in order:
        send(table, ref, episodes[i], n)
        check_table(table, ref, rng)
    restored = D1Table.from_state_dict(table.state_dict())
    restored.set_window(n_step, 0.9)
    check_table(restored, ref, rng)
    for ep in episodes:  # the restored table links what arrives after it to what it holds
        if ep.sent < ep.length:
            send(restored, ref, ep, ep.length - ep.sent)
            check_table(restored, ref, rng)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(programs(), st.integers(0, 2**32 - 1))
def test_prioritized_table_samples_only_whole_transitions(program, seed):
    capacity, episodes, order = program
    table = D1Table(capacity, frame_shape=SMALL, sampler="prioritized")
    ref = Reference(capacity, SMALL, seed)
    rng = np.random.default_rng(seed)
    for i, n in order:
        send(table, ref, episodes[i], n)
        check_table(table, ref, rng, coverage=False)
        if len(table):
            batch = table.sample(8, rng)
            table.update_priorities(batch.indices, rng.uniform(0.0, 3.0, 8))


def test_full_size_frames_of_three_actors_match_byte_for_byte():
    capacity = 600
    table = D1Table(capacity)
    ref = Reference(capacity, (84, 84), seed=7)
    rng = np.random.default_rng(7)
    episodes = [Episode(actor, number, int(rng.integers(30, 260)))
                for number, actor in enumerate(["a", "b", "c"] * 3)]
    running = [0, 1, 2]  # each actor runs one episode at a time
    following = {0: 3, 1: 4, 2: 5, 3: 6, 4: 7, 5: 8}
    while running:
        slot = int(rng.integers(len(running)))
        ep = episodes[running[slot]]
        send(table, ref, ep, min(int(rng.integers(20, 120)), ep.length - ep.sent))
        if ep.sent == ep.length:
            if running[slot] in following:
                running[slot] = following[running[slot]]
            else:
                running.pop(slot)
    assert ref.written > 2 * capacity  # the ring wrapped
    whole = ref.whole()
    assert len(table) == len(whole)
    batch = table.sample(512, rng)
    assert_batch_matches(batch, ref)
    assert np.all(batch.weights == 1.0)
    # s and s' share three of their four frames, and transitions share more: far fewer than
    # the 2 x 4 x 512 frames of whole stacks travel.
    assert len(batch.frames) <= 5 * 512


def test_first_transitions_repeat_f0_and_never_reach_into_another_episode():
    table = D1Table(64, frame_shape=SMALL)
    ref = Reference(64, SMALL, seed=1)
    first, second = Episode("a", 0, 3), Episode("a", 1, 3)
    send(table, ref, first, 3)
    send(table, ref, second, 3)
    batch = table.sample(400, np.random.default_rng(0))
    assert_batch_matches(batch, ref)
    first_ids = {frame.tobytes() for frame in first.frames}
    rebuilt = columns(batch)
    for row, counter in enumerate(batch.indices.tolist()):
        if ref.by_counter[counter][0] is second:
            stacked = [*rebuilt["state"][row], *rebuilt["next_state"][row]]
            assert not {frame.tobytes() for frame in stacked} & first_ids


def test_a_continuation_after_its_frames_were_overwritten_keeps_only_whole_stacks():
    capacity = 20
    table = D1Table(capacity, frame_shape=SMALL)
    ref = Reference(capacity, SMALL, seed=2)
    slow, busy = Episode("slow", 0, 10), Episode("busy", 1, 60)
    send(table, ref, slow, 5)
    for _ in range(6):
        send(table, ref, busy, 5)  # 31 frames: every frame of `slow` is overwritten
    send(table, ref, slow, 5)  # f_6..f_10: only step 9 (f_6..f_10) has all its frames
    check_table(table, ref, np.random.default_rng(3))
    kept = {ref.by_counter[c][1] - 1 for c in ref.whole() if ref.by_counter[c][0] is slow}
    assert kept == {9}


def bad_segments():
    """(what is wrong, how to break a good next segment, words the error must contain): what
    the codec cannot know, the table's own invariants (the codec checks every array)."""
    def replace(**changes):
        return lambda seg: dataclasses.replace(seg, **changes)

    return [
        ("gap", replace(first_step=5), "steps 3..4 are missing"),
        ("duplicate", replace(first_step=1), "steps 1..2 were already stored"),
        ("restart", lambda s: dataclasses.replace(s, first_step=0, frames=np.concatenate(
            [s.frames, s.frames[:1]])), "already started"),
        ("unknown episode", replace(episode=99), "unknown"),
        ("another actor's episode", replace(sender=Sender("r", "actor", "b")), "unknown"),
    ]


def snapshot_of(table: D1Table) -> dict:
    return {k: (v.copy() if isinstance(v, np.ndarray) else v)
            for k, v in table.state_dict().items()}


def assert_same_state(before: dict, after: dict) -> None:
    assert before.keys() == after.keys()
    for key, value in before.items():
        if isinstance(value, np.ndarray):
            assert value.dtype == after[key].dtype and np.array_equal(value, after[key]), key
        else:
            assert value == after[key], key


@pytest.mark.parametrize(("what", "breaks", "words"), bad_segments(),
                         ids=[case[0] for case in bad_segments()])
def test_a_bad_segment_is_rejected_and_nothing_is_stored(what, breaks, words):
    table = D1Table(32, frame_shape=SMALL)
    ref = Reference(32, SMALL, seed=4)
    ep = Episode("a", 0, 40)
    send(table, ref, ep, 3)
    before = snapshot_of(table)
    with pytest.raises(ValueError) as raised:
        table.add(breaks(ref.segment(ep, 3)))
    assert words in str(raised.value), str(raised.value)
    assert_same_state(before, snapshot_of(table))
    send(table, ref, ep, 3)  # the episode still continues where it was
    check_table(table, ref, np.random.default_rng(0))


def test_an_ended_episode_takes_no_more_segments():
    table = D1Table(32, frame_shape=SMALL)
    ref = Reference(32, SMALL, seed=5)
    ep = Episode("a", 0, 3)
    first = ref.segment(ep, 3)
    table.add(first)
    ref.record(ep, first)
    with pytest.raises(ValueError, match="already ended"):
        table.add(dataclasses.replace(first, frames=first.frames.copy()))
    with pytest.raises(ValueError, match="already ended"):
        table.add(dataclasses.replace(ref.segment(ep, 2), first_step=3))


def test_a_segment_longer_than_the_ring_is_refused():
    table = D1Table(8, frame_shape=SMALL)
    ref = Reference(8, SMALL, seed=6)
    with pytest.raises(ValueError, match="do not fit a ring of 8"):
        table.add(ref.segment(Episode("a", 0, 9), 9))
    assert len(table) == 0


def test_open_episodes_are_bounded_and_the_stalest_is_forgotten():
    table = D1Table(256, frame_shape=SMALL, max_open_episodes=3)
    ref = Reference(256, SMALL, seed=8)
    episodes = [Episode("a", number, 10) for number in range(4)]
    for ep in episodes:
        send(table, ref, ep, 2)
    for ep in episodes[1:]:
        send(table, ref, ep, 2)
    with pytest.raises(ValueError, match="unknown"):
        table.add(ref.segment(episodes[0], 2))
    check_table(table, ref, np.random.default_rng(1))


@pytest.mark.parametrize("sampler", ["uniform", "prioritized"])
def test_memory_per_stored_transition_is_within_5_percent_of_one_frame(sampler):
    capacity = 100_000
    table = D1Table(capacity, sampler=sampler)  # zeroed pages: nothing is touched
    assert table.nbytes / capacity / (84 * 84) <= 1.05


def test_sampling_an_empty_table_and_bad_arguments_raise():
    table = D1Table(16, frame_shape=SMALL)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="no sampleable transition"):
        table.sample(4, rng)
    with pytest.raises(ValueError, match="uniformly"):
        table.update_priorities(np.array([0]), np.array([1.0]))
    with pytest.raises(ValueError, match="capacity"):
        D1Table(1)
    with pytest.raises(ValueError, match="sampler"):
        D1Table(16, sampler="greedy")
