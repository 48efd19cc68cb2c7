"""The actor's side of "store transition": the loop's sink, turned into wire messages.

Controller steps accumulate per environment into D1 segments (each frame sent once: the reset
frame opens an episode's first segment, then one new frame per step); meta transitions are sent
in small D2 batches and at every episode end. The writer knows nothing of Zenoh: `publish`
receives (table, payload), so the same code feeds a benchmark or a test. Flat DQN sends no
meta transitions (`meta=False`): it learns from D1 alone.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable

import numpy as np

from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary, MetaTransition
from hdqn.common.transport import codec
from hdqn.common.transport.messages import (
    D1Segment,
    D1Step,
    D2Transitions,
    Sender,
    column_arrays,
    columns,
)

_STEP_NAMES = tuple(spec.name for spec in columns(D1Step))  # what a segment keeps of a step
_OPTION_NAMES = tuple(spec.name for spec in columns(D2Transitions))

RECENT = 100  # episodes and options behind the running means
D2_BATCH = 16  # meta transitions per D2 message at most


class _Segment:
    """The part of one episode not yet sent.

    Its frames are copied into one buffer reused for every segment of its environment, so a
    step holds no reference to the environment's observation and sending stacks nothing.
    """

    def __init__(self, segment_steps: int) -> None:
        self.episode = -1
        self.first_step = 0
        self.frames: np.ndarray | None = None  # (segment_steps + 1, H, W), from the first frame
        self.n_frames = 0
        self.steps: list[tuple] = []
        self.capacity = segment_steps + 1  # the first segment also carries the reset frame

    def begin_episode(self, episode: int) -> None:
        self.episode, self.first_step, self.n_frames, self.steps = episode, 0, 0, []

    def add_frame(self, frame: np.ndarray) -> None:
        if self.frames is None:
            self.frames = np.empty((self.capacity, *frame.shape), frame.dtype)
        self.frames[self.n_frames] = frame
        self.n_frames += 1


class ExperienceWriter:
    """A `TransitionSink` that encodes D1 segments and D2 batches and hands them to `publish`."""

    def __init__(self, sender: Sender, n_envs: int, segment_steps: int,
                 publish: Callable[[str, bytes], None],
                 on_episode: Callable[[EpisodeSummary], None] = lambda summary: None,
                 meta: bool = True) -> None:
        self.sender, self.segment_steps, self.meta = sender, segment_steps, meta
        self.publish, self.on_episode = publish, on_episode
        self.segments = [_Segment(segment_steps) for _ in range(n_envs)]
        self.d2_buffer: list[MetaTransition] = []
        self.episode_base = time.time_ns() // 1000  # episode ids unique across restarts
        self.returns: collections.deque[float] = collections.deque(maxlen=RECENT)
        self.options: collections.deque[bool] = collections.deque(maxlen=RECENT)
        self.episodes = 0
        self.steps_sent = 0  # controller steps handed to `publish`
        self.transitions_sent = 0  # meta transitions handed to `publish`
        self.events: collections.Counter[str] = collections.Counter()

    def controller_transition(self, t: ControllerTransition) -> None:
        segment = self.segments[t.env_index]
        if t.step == 0:
            segment.begin_episode(self.episode_base + t.episode)
            segment.add_frame(t.state[-1])
        segment.add_frame(t.next_state[-1])
        segment.steps.append(tuple(getattr(t, name) for name in _STEP_NAMES))
        episode_end = t.terminal or t.truncated
        if t.goal_reached or episode_end:
            self.options.append(t.goal_reached)
        if len(segment.steps) >= self.segment_steps or episode_end:
            self._send_segment(segment, episode_end)

    def _send_segment(self, segment: _Segment, episode_end: bool) -> None:
        message = D1Segment(
            sender=self.sender, episode=segment.episode, first_step=segment.first_step,
            frames=segment.frames[:segment.n_frames], episode_end=episode_end,
            **column_arrays(D1Segment, segment.steps))
        self.publish("d1", codec.encode(message))
        self.steps_sent += len(segment.steps)
        segment.first_step += len(segment.steps)
        segment.n_frames, segment.steps = 0, []

    def meta_transition(self, t: MetaTransition) -> None:
        if not self.meta:
            return
        # The environment returns a fresh stack each step: holding references copies nothing.
        self.d2_buffer.append(t)
        if len(self.d2_buffer) >= D2_BATCH:
            self._send_d2()

    def _send_d2(self) -> None:
        if not self.d2_buffer:
            return
        batch, self.d2_buffer = self.d2_buffer, []
        rows = [tuple(getattr(t, name) for name in _OPTION_NAMES) for t in batch]
        message = D2Transitions(sender=self.sender, **column_arrays(D2Transitions, rows))
        self.publish("d2", codec.encode(message))
        self.transitions_sent += len(batch)

    def episode_end(self, summary: EpisodeSummary) -> None:
        self._send_d2()
        self.episodes += 1
        self.returns.append(summary.extrinsic_return)
        self.events.update(summary.events)
        self.on_episode(summary)

    def flush(self) -> None:
        """Send the unfinished segments (a clean stop loses nothing)."""
        for segment in self.segments:
            if segment.steps:
                self._send_segment(segment, episode_end=False)
        self._send_d2()

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else 0.0

    @property
    def goal_success(self) -> float:
        return float(np.mean(self.options)) if self.options else 0.0
