"""The messages of a run: one record per table, from the actor's loop to the learner's loss.

Each record names each quantity once, and the same name is used everywhere it travels:

- a controller step (D1): state, goal, action, intrinsic (the critic's reward), extrinsic (the
  game's), goal_reached, terminal, next_state; `done` (goal reached or terminal) is derived,
  never stored; a sampled one also its window (horizon, window_return, window_terminal), which
  flat DQN's n-step target uses;
- a meta step (D2): start_state, goal, extrinsic_return (F, summed over the option),
  end_state, terminal, steps (N), next_goals (the goals that may be chosen at end_state).

Actors send D1Segment and D2Transitions; the replay server stores exactly those records and
answers a SampleRequest with a SampleReply holding a D1Batch or a D2Batch, which the learner
trains on as they are, or, to a learner on its host, with a SharedSampleReply: the batch's
columns and where its frames lie in the server's shared tables (`shared_tables.py`). A batch
carries each frame once (`frames`) and, per item, the indices of the frames that make its
states, oldest first: s and s' of a controller step share all but one frame, and the steps
of one batch often share more. Each table's columns are declared once below (`column`), and
the codec (`codec.py`), the replay tables and the actors derive their checks, storage and
packing from them; the codec checks every message that arrives against the run's `Shapes`,
and nothing after it checks again.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

SCHEMA_VERSION = 4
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

    @property
    def dims(self) -> dict[str, tuple[int, ...]]:
        """The per-item dimensions a column may name."""
        return {"state": self.state, "stack": (self.stack,), "n_goals": (self.n_goals,)}


@dataclass(frozen=True)
class Sender:
    """Who sent a message: every message names its run, role and id."""

    run: str
    role: str
    id: str


def stacks(frames: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(B, stack, *frame) states from a batch's frames and one (B, stack) index array."""
    return frames[index]


# --- each table's columns, once -----------------------------------------------------------
#
# A column is a field of a record declared with `column(...)`: its dtype, the shape of one item
# (named after `Shapes.dims`) and the bounds every value keeps. The codec checks what arrives
# against these declarations, the replay tables allocate their storage from them and the actors
# pack their steps by them, so a column is written here and nowhere else.

_COLUMN = "hdqn.column"


@dataclass(frozen=True)
class Column:
    """One column of a table: what each item holds and the bounds its values keep."""

    name: str
    dtype: str  # a wire dtype name: uint8, bool, int32, int64, float32
    item: tuple[str, ...] = ()  # per-item dimensions, by name in `Shapes.dims`
    below: str | None = None  # every value < this bound (n_actions, n_goals, frame_rows)
    at_least: int | None = None
    finite: bool = False
    nonnegative: bool = False
    any_true: bool = False  # each item holds at least one True (a goal that may be chosen)

    def item_shape(self, dims: Mapping[str, tuple[int, ...]]) -> tuple[int, ...]:
        return tuple(size for name in self.item for size in dims[name])

    def violation(self, values: np.ndarray, bounds: Mapping[str, int]) -> str | None:
        """What in `values` breaks this column's bounds, or None when nothing does; `below` is
        checked where `bounds` gives its limit (a replay table does not know n_actions)."""
        if not values.size:
            return None
        if self.below in bounds and int(values.max()) >= bounds[self.below]:
            return f"{self.name}: every value must be < {bounds[self.below]}, got " \
                   f"{int(values.max())}"
        if self.at_least is not None and int(values.min()) < self.at_least:
            return f"{self.name}: every value must be >= {self.at_least}, got " \
                   f"{int(values.min())}"
        if self.finite and not np.isfinite(values).all():
            return f"{self.name}: values must be finite"
        if self.nonnegative and float(values.min()) < 0:
            return f"{self.name}: values must be >= 0"
        if self.any_true and not values.reshape(len(values), -1).any(axis=1).all():
            return f"{self.name}: every item must hold at least one True"
        return None


def column(dtype: str, *item: str, **bounds: Any) -> Any:
    """Declare a record's field as a column (see `Column`); its arrays hold one row per item."""
    return field(metadata={_COLUMN: (dtype, item, bounds)})


@functools.cache
def columns(record: type) -> tuple[Column, ...]:
    """The columns of a record type, in field order."""
    return tuple(Column(f.name, f.metadata[_COLUMN][0], f.metadata[_COLUMN][1],
                        **f.metadata[_COLUMN][2])
                 for f in fields(record) if _COLUMN in f.metadata)


def column_arrays(record: type, rows: Sequence[Sequence[Any]]) -> dict[str, np.ndarray]:
    """One array per column of `record` from rows of values in column order (an actor's steps)."""
    return {spec.name: np.array(values, spec.dtype)
            for spec, values in zip(columns(record), zip(*rows, strict=True), strict=True)}


@dataclass(frozen=True, eq=False, kw_only=True)
class D1Step:
    """A controller step's columns (D1): what an actor's segment carries per step, the table
    stores per slot and a batch samples."""

    action: np.ndarray = column("uint8", below="n_actions")
    goal: np.ndarray = column("uint8", below="n_goals")
    intrinsic: np.ndarray = column("float32", finite=True)  # the critic's reward
    extrinsic: np.ndarray = column("float32", finite=True)  # the game's reward
    goal_reached: np.ndarray = column("bool")
    terminal: np.ndarray = column("bool")


@dataclass(frozen=True, eq=False, kw_only=True)
class D2Option:
    """A meta step's columns (D2) other than its states, whose form differs in a batch."""

    goal: np.ndarray = column("uint8", below="n_goals")
    extrinsic_return: np.ndarray = column("float32", finite=True)  # F, over the option
    terminal: np.ndarray = column("bool")
    steps: np.ndarray = column("int32", at_least=1)  # N
    next_goals: np.ndarray = column("bool", "n_goals", any_true=True)  # choosable at end_state


@dataclass(frozen=True, eq=False, kw_only=True)
class Sampled:
    """What every sampled batch carries beside its table's columns: each frame once, and per
    item where it is stored (for priority updates) and its importance weight (1 when uniform)."""

    frames: np.ndarray  # uint8 (U, *frame)
    indices: np.ndarray = column("int64", at_least=0)
    weights: np.ndarray = column("float32", finite=True, nonnegative=True)


@dataclass(frozen=True, eq=False, kw_only=True)
class D1Segment(D1Step):
    """Consecutive controller steps of one actor's episode; each frame is sent once.

    `frames` holds the n new frames f_{k+1}..f_{k+n} of steps k..k+n-1 (k = first_step), with
    the reset frame f_0 first when k is 0. Step t goes from state s_t (f_{t-stack+1}..f_t, f_0
    repeated below 0) to s_{t+1}.
    """

    sender: Sender  # sender.id is the actor
    episode: int
    first_step: int
    frames: np.ndarray  # uint8 (n or n + 1, *frame)
    episode_end: bool  # the segment closes the episode (terminal or truncated)

    @property
    def n_steps(self) -> int:
        return int(self.action.shape[0])


@dataclass(frozen=True, eq=False, kw_only=True)
class D2Transitions(D2Option):
    """Meta-controller steps, one whole option each."""

    sender: Sender
    start_state: np.ndarray = column("uint8", "state")
    end_state: np.ndarray = column("uint8", "state")

    def __len__(self) -> int:
        return int(self.goal.shape[0])


@dataclass(frozen=True, eq=False, kw_only=True)
class D1Batch(D1Step, Sampled):
    """A minibatch of controller steps, frames once each, each step with its window: the
    `horizon` steps from it (1 unless the table samples n-step windows), their extrinsic
    rewards discounted (`window_return`), whether the last is terminal (`window_terminal`);
    `next_state` is the state after the window, which for a 1-step window is the step's s'."""

    state: np.ndarray = column("int32", "stack", at_least=0, below="frame_rows")
    next_state: np.ndarray = column("int32", "stack", at_least=0, below="frame_rows")
    horizon: np.ndarray = column("int32", at_least=1)
    window_return: np.ndarray = column("float32", finite=True)
    window_terminal: np.ndarray = column("bool")

    table = "d1"

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def done(self) -> np.ndarray:
        """The controller's bootstrap ends where its option ends: goal reached or terminal."""
        return self.goal_reached | self.terminal


@dataclass(frozen=True, eq=False, kw_only=True)
class D2Batch(D2Option, Sampled):
    """A minibatch of meta steps, frames once each: the states are rows of `frames`."""

    start_state: np.ndarray = column("int32", "stack", at_least=0, below="frame_rows")
    end_state: np.ndarray = column("int32", "stack", at_least=0, below="frame_rows")

    table = "d2"

    def __len__(self) -> int:
        return int(self.goal.shape[0])


Batch = D1Batch | D2Batch
BATCH_TYPES: dict[str, type[D1Batch] | type[D2Batch]] = {"d1": D1Batch, "d2": D2Batch}


@dataclass(frozen=True)
class SampleRequest:
    """A learner asks for a minibatch of one table; `request_id` comes back in the answer.

    `host` says where the learner runs (`shared_tables.host_identity`; "" for nowhere in
    particular): a replay server on the same host answers with a `SharedSampleReply` of up to
    `count` batches (as many as its rate limiter allows, at least one), so that small batches
    share a query's cost; any other answer holds one batch.
    """

    sender: Sender
    table: str
    batch_size: int
    request_id: int
    host: str = ""
    count: int = 1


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


@dataclass(frozen=True, eq=False, kw_only=True)
class FrameRefs:
    """Where a batch's frames lie in its table's shared file: the slots they are gathered from
    (D1: one per distinct frame; D2: one per item, its start and end stacks) and the generation
    each slot held when the batch was sampled."""

    slots: np.ndarray = column("int64", at_least=0)
    generations: np.ndarray = column("int64", at_least=0)


@dataclass(frozen=True, eq=False)
class SharedSampleReply:
    """Sampled batches of one table whose frames stay in the replay server's shared table
    file, one after another: every batch's frame refs (`frame_counts` of them each), and every
    batch's columns (`items`, the same number of items each; a batch's state rows index its
    own frames). The learner gathers the frames itself and builds each Batch (`batch`)."""

    sender: Sender
    request_id: int
    progress: ReplayProgress
    table: str
    file: str  # the table file's name, in the run's shared directory
    token: int  # the one the file's header holds
    refs: FrameRefs
    items: dict[str, np.ndarray]
    frame_counts: np.ndarray  # int64, per batch: how many of `refs` are its

    @property
    def batch_size(self) -> int:
        return len(self.items["indices"]) // len(self.frame_counts)

    def batch(self, part: int, frames: np.ndarray) -> D1Batch | D2Batch:
        """Batch number `part` with these frames."""
        size = self.batch_size
        rows = slice(part * size, (part + 1) * size)
        return BATCH_TYPES[self.table](frames=frames,
                                       **{name: v[rows] for name, v in self.items.items()})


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
    indices: np.ndarray = column("int64", at_least=0)
    priorities: np.ndarray = column("float32", finite=True, nonnegative=True)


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


@dataclass(frozen=True)
class ParamsPart:
    """One piece of an encoded `Params`, which crosses in pieces (`params_parts.py`): `part`
    of `parts`, the whole being `size` bytes."""

    sender: Sender
    version: int
    part: int
    parts: int
    size: int
    data: bytes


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


Message = (D1Segment | D2Transitions | SampleRequest | SampleReply | SharedSampleReply | NotReady
           | PriorityUpdate | Params | ParamsPart | Status | Stats)
