"""Messages of random content in the Montezuma shapes, for the codec, storage and learner.

The tests check the codec, the replay tables and the update step on these, and the benches
time the same messages, so a figure measures what the tests prove correct.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hdqn.common.transport.codec import WireLimits
from hdqn.common.transport.messages import (
    D1Batch,
    D1Segment,
    D2Batch,
    D2Transitions,
    Sender,
    Shapes,
)

MONTEZUMA = Shapes(frame=(84, 84), stack=4, n_actions=18, n_goals=6)
LIMITS = WireLimits(MONTEZUMA)
ACTOR = Sender("default", "actor", "a0")
REPLAY = Sender("default", "replay", "0")


def segment(rng: np.random.Generator, n: int = 5, first_step: int = 0,
            shapes: Shapes = MONTEZUMA, sender: Sender = ACTOR, episode: int = 3,
            episode_end: bool = True, **changes: Any) -> D1Segment:
    """A D1 segment of random content; `changes` replace fields."""
    fields = dict(
        sender=sender, episode=episode, first_step=first_step,
        frames=rng.integers(0, 256, (n + (first_step == 0), *shapes.frame), dtype=np.uint8),
        action=rng.integers(0, shapes.n_actions, n, dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        intrinsic=rng.standard_normal(n).astype(np.float32),
        extrinsic=rng.standard_normal(n).astype(np.float32),
        goal_reached=rng.random(n) < 0.5, terminal=np.arange(n) == n - 1,
        episode_end=episode_end)
    fields.update(changes)
    return D1Segment(**fields)


def transitions(rng: np.random.Generator, n: int = 3, shapes: Shapes = MONTEZUMA,
                sender: Sender = ACTOR, **changes: Any) -> D2Transitions:
    """D2 transitions of random content (at least one goal choosable after each)."""
    next_goals = rng.random((n, shapes.n_goals)) < 0.7
    next_goals[:, 0] = True
    fields = dict(
        sender=sender, start_state=rng.integers(0, 256, (n, *shapes.state), dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        extrinsic_return=rng.standard_normal(n).astype(np.float32),
        end_state=rng.integers(0, 256, (n, *shapes.state), dtype=np.uint8),
        terminal=rng.random(n) < 0.5, steps=rng.integers(1, 50, n, dtype=np.int32),
        next_goals=next_goals)
    fields.update(changes)
    return D2Transitions(**fields)


def d1_batch(rng: np.random.Generator, n: int = 4, shapes: Shapes = MONTEZUMA,
             **changes: Any) -> D1Batch:
    """A D1 batch whose states share frames as a real one does (s' is s shifted by one), each
    step its own 1-step window."""
    frames = rng.integers(0, 256, (n + shapes.stack, *shapes.frame), dtype=np.uint8)
    window = np.arange(shapes.stack, dtype=np.int32)
    starts = rng.integers(0, n, n).astype(np.int32)
    fields = dict(
        frames=frames, state=starts[:, None] + window, next_state=starts[:, None] + window + 1,
        action=rng.integers(0, shapes.n_actions, n, dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        intrinsic=rng.standard_normal(n).astype(np.float32),
        extrinsic=rng.standard_normal(n).astype(np.float32),
        goal_reached=rng.random(n) < 0.3, terminal=rng.random(n) < 0.2,
        indices=np.arange(n, dtype=np.int64), weights=np.ones(n, np.float32))
    fields.update(changes)
    fields = {"horizon": np.ones(n, np.int32), "window_return": fields["extrinsic"],
              "window_terminal": fields["terminal"], **fields}
    return D1Batch(**fields)


def d2_batch(rng: np.random.Generator, n: int = 4, shapes: Shapes = MONTEZUMA,
             **changes: Any) -> D2Batch:
    """A D2 batch of random content, its start and end states apart in its frames."""
    stack = shapes.stack
    index = np.arange(n * stack, dtype=np.int32).reshape(n, stack)
    next_goals = rng.random((n, shapes.n_goals)) < 0.7
    next_goals[:, -1] = True
    fields = dict(
        frames=rng.integers(0, 256, (2 * n * stack, *shapes.frame), dtype=np.uint8),
        start_state=index, end_state=index + n * stack,
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        extrinsic_return=rng.standard_normal(n).astype(np.float32),
        terminal=rng.random(n) < 0.3, steps=rng.integers(1, 50, n, dtype=np.int32),
        next_goals=next_goals, indices=np.arange(n, dtype=np.int64),
        weights=np.ones(n, np.float32))
    fields.update(changes)
    return D2Batch(**fields)
