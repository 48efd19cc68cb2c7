"""The messages of a run: one record per table, from the actor's loop to the learner's loss.

Each record names each quantity once, and the same name is used everywhere it travels:

- a controller step (D1): state, goal, action, intrinsic (the critic's reward), extrinsic (the
  game's), goal_reached, terminal, next_state; `done` (goal reached or terminal) is derived,
  never stored;
- a meta step (D2): start_state, goal, extrinsic_return (F, summed over the option),
  end_state, terminal, steps (N), next_goals (the goals that may be chosen at end_state).

Actors send D1Segment and D2Transitions; the replay server stores exactly those records and
answers a SampleRequest with a SampleReply holding a D1Batch or a D2Batch, which the learner
trains on as they are. A batch carries each frame once (`frames`) and, per item, the indices
of the frames that make its states, oldest first: s and s' of a controller step share all
but one frame, and the steps of one batch often share more. The codec (`codec.py`) checks
every message that arrives against the run's `Shapes`; nothing after it checks again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SCHEMA_VERSION = 2
TABLES = ("d1", "d2")
HOLD_INSERTS = "hold_inserts"  # a replay server's status: actors hold their data for now


@dataclass(frozen=True)
class Shapes:
    """What arrays of a run look like: a domain's frames, actions and goals."""

    frame: tuple[int, ...]  # one frame, uint8
    stack: int  # frames per state, oldest first
    n_actions: int
    n_goals: int

    @property
    def state(self) -> tuple[int, ...]:
        return (self.stack, *self.frame)


@dataclass(frozen=True)
class Sender:
    """Who sent a message: every message names its run, role and id."""

    run: str
    role: str
    id: str


def stacks(frames: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(B, stack, *frame) states from a batch's frames and one (B, stack) index array."""
    return frames[index]


@dataclass(frozen=True, eq=False)
class D1Segment:
    """Consecutive controller steps of one actor's episode; each frame is sent once.

    `frames` holds the n new frames f_{k+1}..f_{k+n} of steps k..k+n-1 (k = first_step), with
    the reset frame f_0 first when k is 0. Step t goes from state s_t (f_{t-stack+1}..f_t, f_0
    repeated below 0) to s_{t+1}.
    """

    sender: Sender  # sender.id is the actor
    episode: int
    first_step: int
    frames: np.ndarray  # uint8 (n or n + 1, *frame)
    action: np.ndarray  # uint8 (n,)
    goal: np.ndarray  # uint8 (n,)
    intrinsic: np.ndarray  # float32 (n,)
    extrinsic: np.ndarray  # float32 (n,)
    goal_reached: np.ndarray  # bool (n,)
    terminal: np.ndarray  # bool (n,)
    episode_end: bool  # the segment closes the episode (terminal or truncated)

    @property
    def n_steps(self) -> int:
        return int(self.action.shape[0])


@dataclass(frozen=True, eq=False)
class D2Transitions:
    """Meta-controller steps, one whole option each."""

    sender: Sender
    start_state: np.ndarray  # uint8 (n, stack, *frame)
    goal: np.ndarray  # uint8 (n,)
    extrinsic_return: np.ndarray  # float32 (n,): F
    end_state: np.ndarray  # uint8 (n, stack, *frame)
    terminal: np.ndarray  # bool (n,)
    steps: np.ndarray  # int32 (n,) >= 1: N
    next_goals: np.ndarray  # bool (n, n_goals): choosable at end_state, at least one

    def __len__(self) -> int:
        return int(self.goal.shape[0])


@dataclass(frozen=True, eq=False)
class D1Batch:
    """A minibatch of controller steps, frames once each."""

    frames: np.ndarray  # uint8 (U, *frame)
    state: np.ndarray  # int32 (B, stack): rows of `frames`
    next_state: np.ndarray  # int32 (B, stack)
    action: np.ndarray  # uint8 (B,)
    goal: np.ndarray  # uint8 (B,)
    intrinsic: np.ndarray  # float32 (B,)
    extrinsic: np.ndarray  # float32 (B,)
    goal_reached: np.ndarray  # bool (B,)
    terminal: np.ndarray  # bool (B,)
    indices: np.ndarray  # int64 (B,): for priority updates
    weights: np.ndarray  # float32 (B,): importance weights (1 when uniform)

    table = "d1"

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def done(self) -> np.ndarray:
        """The controller's bootstrap ends where its option ends: goal reached or terminal."""
        return self.goal_reached | self.terminal


@dataclass(frozen=True, eq=False)
class D2Batch:
    """A minibatch of meta steps, frames once each."""

    frames: np.ndarray  # uint8 (U, *frame)
    start_state: np.ndarray  # int32 (B, stack)
    end_state: np.ndarray  # int32 (B, stack)
    goal: np.ndarray  # uint8 (B,)
    extrinsic_return: np.ndarray  # float32 (B,)
    terminal: np.ndarray  # bool (B,)
    steps: np.ndarray  # int32 (B,)
    next_goals: np.ndarray  # bool (B, n_goals)
    indices: np.ndarray  # int64 (B,)
    weights: np.ndarray  # float32 (B,)

    table = "d2"

    def __len__(self) -> int:
        return int(self.goal.shape[0])


Batch = D1Batch | D2Batch
BATCH_TYPES: dict[str, type[D1Batch] | type[D2Batch]] = {"d1": D1Batch, "d2": D2Batch}


@dataclass(frozen=True)
class SampleRequest:
    """A learner asks for a minibatch of one table; `request_id` comes back in the answer."""

    sender: Sender
    table: str
    batch_size: int
    request_id: int


@dataclass(frozen=True)
class ReplayProgress:
    """How much experience one replay server has taken in, carried by every sample answer.

    `incarnation` is drawn when the server starts, so a learner can tell a restarted server
    (whose count starts again from 0) from a running one; `env_steps` counts the controller
    steps this incarnation inserted into D1.
    """

    incarnation: int
    env_steps: int


@dataclass(frozen=True, eq=False)
class SampleReply:
    sender: Sender
    request_id: int
    progress: ReplayProgress
    batch: D1Batch | D2Batch

    @property
    def table(self) -> str:
        return self.batch.table


@dataclass(frozen=True)
class NotReady:
    """A sample request that must wait (rate limiter, minimum size); `reason` says why."""

    sender: Sender
    table: str
    request_id: int
    progress: ReplayProgress
    reason: str


@dataclass(frozen=True, eq=False)
class PriorityUpdate:
    """New priorities for sampled items of a prioritized table."""

    sender: Sender
    table: str
    indices: np.ndarray  # int64 (K,) >= 0
    priorities: np.ndarray  # float32 (K,) finite, >= 0


@dataclass(frozen=True, eq=False)
class Params:
    """The learner's networks with the schedule the actors follow; names are prefixed by
    network ("controller.", "meta.", "q.")."""

    sender: Sender
    version: int
    arrays: dict[str, np.ndarray]  # float32 or float16
    epsilon: float  # the exploration the learner schedules: h-DQN's epsilon2, flat DQN's
    phase: int
    env_steps: int
    updates: int


Scalar = int | float | str | bool


@dataclass(frozen=True)
class Status:
    """Counters of a process: scalars, or maps of scalars nested one level."""

    sender: Sender
    counters: dict[str, Scalar | dict[str, Scalar]] = field(default_factory=dict)


@dataclass(frozen=True)
class Stats:
    """Episode or training statistics: numbers by name."""

    sender: Sender
    values: dict[str, float] = field(default_factory=dict)


Message = (D1Segment | D2Transitions | SampleRequest | SampleReply | NotReady | PriorityUpdate
           | Params | Status | Stats)
