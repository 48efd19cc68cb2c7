"""The wire codec: every message that crosses Zenoh is encoded and validated here.

msgpack only, never pickle: a payload from the network can at worst be rejected, never run
code. Every message is a map with the schema version `v`, its `kind` and the sender's `run`,
`role` and `id`; an ndarray travels as `{dtype, shape, data}` with the bytes raw and
little-endian, and is decoded with `np.frombuffer` (a read-only view, no copy). Everything that
arrives is checked before use (size before parsing, then version, kind, names, dtypes, shapes,
value ranges) and a failure is a `WireError` whose `reason` is a short word fit for a counter.
Encoders run the same checks, so a bad message fails at its sender too.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

SCHEMA_VERSION = 1
N_ACTIONS = 18  # ALE's full action set
FRAME_SHAPE = (84, 84)
STACK = 4
_INT64_MAX = 2**63 - 1
_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")

# Little-endian on the wire whatever the host; only these dtypes are accepted.
_DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("|u1"),
    "bool": np.dtype("|b1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float16": np.dtype("<f2"),
    "float32": np.dtype("<f4"),
}
_DTYPE_NAMES = {dtype: name for name, dtype in _DTYPES.items()}

REASONS = ("not_msgpack", "truncated", "too_large", "bad_version", "bad_kind", "missing_field",
           "bad_type", "bad_name", "bad_dtype", "bad_shape", "out_of_range")


class WireError(ValueError):
    """A message that cannot be accepted; `reason` is one of REASONS, `detail` says why."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class WireLimits:
    """What a receiver accepts; the defaults fit the paper's setup."""

    max_payload: int = 64 * 2**20
    n_goals: int = 6
    max_segment_steps: int = 1000  # the bound of actor.segment_steps
    max_batch: int = 4096
    max_text: int = 256
    max_entries: int = 1024

    @classmethod
    def from_config(cls, config: Any) -> WireLimits:
        """Limits from a `Config`: the six entities of room 1, the rope as an optional seventh."""
        return cls(max_payload=config.zenoh.max_message_mib * 2**20,
                   n_goals=6 + int(config.montezuma.include_rope))


DEFAULT_LIMITS = WireLimits()
Payload = bytes | bytearray | memoryview


@dataclass(frozen=True)
class Sender:
    """Who sent a message: every message names its run, role and id."""

    run: str
    role: str
    id: str


@dataclass(frozen=True, eq=False)
class D1Segment:
    """Consecutive controller steps of one actor's episode; each frame is sent once.

    `frames` holds n_steps frames, or n_steps + 1 when `first_step` is 0: the first segment of
    an episode carries the reset frame f0 first. Step t goes from frame f_t to f_{t+1}.
    """

    sender: Sender
    actor: str
    episode: int
    first_step: int
    frames: np.ndarray  # uint8 (F, 84, 84)
    action: np.ndarray  # uint8 (n,) < 18
    goal: np.ndarray  # uint8 (n,) < n_goals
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
    """A batch of meta-controller transitions (s0, goal, F, sN, terminal, steps)."""

    sender: Sender
    s0: np.ndarray  # uint8 (N, 4, 84, 84)
    goal: np.ndarray  # uint8 (N,)
    F: np.ndarray  # float32 (N,), the option's summed extrinsic reward
    sN: np.ndarray  # uint8 (N, 4, 84, 84)
    terminal: np.ndarray  # bool (N,)
    steps: np.ndarray  # int32 (N,) >= 1

    def __len__(self) -> int:
        return int(self.goal.shape[0])


@dataclass(frozen=True)
class SampleRequest:
    """A learner asks for a minibatch of one table; `request_id` comes back in the reply."""

    sender: Sender
    table: str  # "d1" | "d2"
    batch_size: int
    request_id: int


@dataclass(frozen=True, eq=False)
class SampleReply:
    """A minibatch ready for the network; keys as in D1_BATCH / D2_BATCH (+ PRIORITY_BATCH)."""

    sender: Sender
    table: str
    request_id: int
    batch: dict[str, np.ndarray]


@dataclass(frozen=True)
class NotReady:
    """A sample request that must wait (rate limiter, minimum size); `reason` says why."""

    sender: Sender
    table: str
    request_id: int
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
    """Network parameters with the schedule the actors follow."""

    sender: Sender
    version: int
    arrays: dict[str, np.ndarray]  # float32 or float16
    epsilon2: float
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

# The batch a sample reply holds: name -> (dtype, trailing shape).
D1_BATCH: dict[str, tuple[str, tuple[int, ...]]] = {
    "s": ("uint8", (STACK, *FRAME_SHAPE)), "s_next": ("uint8", (STACK, *FRAME_SHAPE)),
    "action": ("uint8", ()), "goal": ("uint8", ()), "reward": ("float32", ()),
    "extrinsic": ("float32", ()), "done": ("bool", ()),
}
D2_BATCH: dict[str, tuple[str, tuple[int, ...]]] = {
    "s0": ("uint8", (STACK, *FRAME_SHAPE)), "goal": ("uint8", ()), "F": ("float32", ()),
    "sN": ("uint8", (STACK, *FRAME_SHAPE)), "terminal": ("bool", ()), "steps": ("int32", ()),
}
PRIORITY_BATCH: dict[str, tuple[str, tuple[int, ...]]] = {
    "indices": ("int64", ()), "weights": ("float32", ()),
}
TABLES = ("d1", "d2")
_BATCH_OF_TABLE = {"d1": D1_BATCH, "d2": D2_BATCH}


def batch_nbytes(table: str, batch_size: int) -> int:
    """Bytes of the arrays of a sample reply, to refuse a request whose reply would be too big."""
    spec = {**_BATCH_OF_TABLE[table], **PRIORITY_BATCH}
    per_item = sum(_DTYPES[dtype].itemsize * math.prod(shape) for dtype, shape in spec.values())
    return batch_size * per_item


# ---------------------------------------------------------------------------------------------
# checks shared by encoders and decoders


def _check_name(value: Any, what: str) -> str:
    if not isinstance(value, str):
        raise WireError("bad_type", f"{what}: expected a string, got {type(value).__name__}")
    if not _NAME.match(value):
        raise WireError("bad_name", f"{what}: expected 1-64 of [A-Za-z0-9_.-], got {value[:80]!r}")
    return value


def _check_int(value: Any, what: str, lo: int = 0, hi: int = _INT64_MAX) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise WireError("bad_type", f"{what}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError("out_of_range", f"{what}: expected {lo}..{hi}, got {value}")
    return value


def _check_float(value: Any, what: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise WireError("bad_type", f"{what}: expected a number, got {type(value).__name__}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise WireError("out_of_range", f"{what}: expected a finite number in [{lo}, {hi}], "
                                        f"got {value}")
    return float(value)


def _check_bool(value: Any, what: str) -> bool:
    if not isinstance(value, bool):
        raise WireError("bad_type", f"{what}: expected a boolean, got {type(value).__name__}")
    return value


def _check_text(value: Any, what: str, limits: WireLimits) -> str:
    if not isinstance(value, str):
        raise WireError("bad_type", f"{what}: expected a string, got {type(value).__name__}")
    if len(value) > limits.max_text:
        raise WireError("too_large", f"{what}: at most {limits.max_text} characters, "
                                     f"got {len(value)}")
    return value


def _check_table(value: Any, what: str = "table") -> str:
    if value not in TABLES:
        raise WireError("out_of_range", f"{what}: expected one of {', '.join(TABLES)}, "
                                        f"got {str(value)[:40]!r}")
    return value


def _check_array(array: Any, what: str, dtype: str | tuple[str, ...],
                 shape: tuple[int | None, ...]) -> np.ndarray:
    """An ndarray of an allowed dtype whose shape matches (None matches any length)."""
    if not isinstance(array, np.ndarray):
        raise WireError("bad_type", f"{what}: expected an ndarray, got {type(array).__name__}")
    allowed = (dtype,) if isinstance(dtype, str) else dtype
    if _DTYPE_NAMES.get(array.dtype.newbyteorder("<")) not in allowed:
        raise WireError("bad_dtype", f"{what}: expected {' or '.join(allowed)}, got {array.dtype}")
    if array.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(array.shape, shape, strict=True)):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise WireError("bad_shape", f"{what}: expected shape {wanted}, got {array.shape}")
    if array.dtype == np.bool_ and array.size and array.view(np.uint8).max() > 1:
        raise WireError("out_of_range", f"{what}: booleans must be 0 or 1")
    return array


def _check_below(array: np.ndarray, bound: int, what: str) -> None:
    if array.size and int(array.max()) >= bound:
        raise WireError("out_of_range", f"{what}: every value must be < {bound}, "
                                        f"got {int(array.max())}")


def _check_finite(array: np.ndarray, what: str, nonnegative: bool = False) -> None:
    if array.size and not np.isfinite(array).all():
        raise WireError("out_of_range", f"{what}: values must be finite")
    if nonnegative and array.size and float(array.min()) < 0:
        raise WireError("out_of_range", f"{what}: values must be >= 0")


def _check_count(n: int, what: str, hi: int) -> None:
    if not 1 <= n <= hi:
        raise WireError("out_of_range", f"{what}: expected 1..{hi} items, got {n}")


def _check_sender(sender: Any) -> Sender:
    if not isinstance(sender, Sender):
        raise WireError("bad_type", f"sender: expected a Sender, got {type(sender).__name__}")
    for part in ("run", "role", "id"):
        _check_name(getattr(sender, part), part)
    return sender


def _check_d1_segment(m: D1Segment, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_name(m.actor, "actor")
    _check_int(m.episode, "episode")
    _check_int(m.first_step, "first_step")
    _check_bool(m.episode_end, "episode_end")
    action = _check_array(m.action, "action", "uint8", (None,))
    n = action.shape[0]
    _check_count(n, "action (steps in the segment)", limits.max_segment_steps)
    n_frames = n + 1 if m.first_step == 0 else n
    _check_array(m.frames, "frames", "uint8", (n_frames, *FRAME_SHAPE))
    _check_below(action, N_ACTIONS, "action")
    _check_below(_check_array(m.goal, "goal", "uint8", (n,)), limits.n_goals, "goal")
    for name in ("intrinsic", "extrinsic"):
        _check_finite(_check_array(getattr(m, name), name, "float32", (n,)), name)
    for name in ("goal_reached", "terminal"):
        _check_array(getattr(m, name), name, "bool", (n,))


def _check_d2_transitions(m: D2Transitions, limits: WireLimits) -> None:
    _check_sender(m.sender)
    goal = _check_array(m.goal, "goal", "uint8", (None,))
    n = goal.shape[0]
    _check_count(n, "goal (transitions in the batch)", limits.max_batch)
    _check_below(goal, limits.n_goals, "goal")
    for name in ("s0", "sN"):
        _check_array(getattr(m, name), name, "uint8", (n, STACK, *FRAME_SHAPE))
    _check_finite(_check_array(m.F, "F", "float32", (n,)), "F")
    _check_array(m.terminal, "terminal", "bool", (n,))
    steps = _check_array(m.steps, "steps", "int32", (n,))
    if int(steps.min()) < 1:
        raise WireError("out_of_range", f"steps: every value must be >= 1, got {int(steps.min())}")


def _check_sample_request(m: SampleRequest, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_table(m.table)
    _check_int(m.batch_size, "batch_size", 1, limits.max_batch)
    _check_int(m.request_id, "request_id")


def _check_batch(table: str, batch: Any, limits: WireLimits) -> None:
    if not isinstance(batch, dict):
        raise WireError("bad_type", f"batch: expected a map, got {type(batch).__name__}")
    spec = _BATCH_OF_TABLE[table]
    optional = PRIORITY_BATCH if "indices" in batch or "weights" in batch else {}
    expected = {**spec, **optional}
    if set(batch) != set(expected):
        missing = sorted(set(expected) - set(batch))
        extra = sorted(set(batch) - set(expected))
        raise WireError("missing_field" if missing else "bad_shape",
                        f"batch of {table}: missing {missing}, unexpected {extra}")
    first = batch[next(iter(spec))]
    n = first.shape[0] if isinstance(first, np.ndarray) and first.ndim else 0
    _check_count(n, f"batch of {table}", limits.max_batch)
    for name, (dtype, trailing) in expected.items():
        _check_array(batch[name], name, dtype, (n, *trailing))
    _check_below(batch["goal"], limits.n_goals, "goal")
    if table == "d1":
        _check_below(batch["action"], N_ACTIONS, "action")
        _check_finite(batch["reward"], "reward")
        _check_finite(batch["extrinsic"], "extrinsic")
    else:
        _check_finite(batch["F"], "F")
        if int(batch["steps"].min()) < 1:
            raise WireError("out_of_range", "steps: every value must be >= 1")
    if optional:
        _check_finite(batch["weights"], "weights", nonnegative=True)
        if int(batch["indices"].min()) < 0:
            raise WireError("out_of_range", "indices: must be >= 0")


def _check_sample_reply(m: SampleReply, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_table(m.table)
    _check_int(m.request_id, "request_id")
    _check_batch(m.table, m.batch, limits)


def _check_not_ready(m: NotReady, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_table(m.table)
    _check_int(m.request_id, "request_id")
    _check_text(m.reason, "reason", limits)


def _check_priority_update(m: PriorityUpdate, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_table(m.table)
    indices = _check_array(m.indices, "indices", "int64", (None,))
    _check_count(indices.shape[0], "indices", limits.max_batch)
    if int(indices.min()) < 0:
        raise WireError("out_of_range", "indices: must be >= 0")
    priorities = _check_array(m.priorities, "priorities", "float32", (indices.shape[0],))
    _check_finite(priorities, "priorities", nonnegative=True)


def _check_params(m: Params, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_int(m.version, "version")
    _check_float(m.epsilon2, "epsilon2", 0.0, 1.0)
    _check_int(m.phase, "phase")
    _check_int(m.env_steps, "env_steps")
    _check_int(m.updates, "updates")
    if not isinstance(m.arrays, dict):
        raise WireError("bad_type", f"arrays: expected a map, got {type(m.arrays).__name__}")
    if len(m.arrays) > limits.max_entries:
        raise WireError("too_large", f"arrays: at most {limits.max_entries}, got {len(m.arrays)}")
    for name, array in m.arrays.items():
        _check_text(name, "array name", limits)
        if not isinstance(array, np.ndarray) or array.ndim > 8:
            raise WireError("bad_shape", f"arrays[{name!r}]: expected an ndarray of at most 8 "
                                         "dimensions")
        _check_array(array, f"arrays[{name!r}]", ("float32", "float16"), (None,) * array.ndim)
        _check_finite(array, f"arrays[{name!r}]")


def _check_scalar(value: Any, what: str, limits: WireLimits) -> None:
    if isinstance(value, str):
        _check_text(value, what, limits)
    elif isinstance(value, float):
        if math.isnan(value):
            raise WireError("out_of_range", f"{what}: NaN")
    elif not isinstance(value, (int, bool)):
        raise WireError("bad_type", f"{what}: expected a number or string, "
                                    f"got {type(value).__name__}")


def _check_counters(counters: Any, what: str, limits: WireLimits, nested: bool) -> None:
    if not isinstance(counters, dict):
        raise WireError("bad_type", f"{what}: expected a map, got {type(counters).__name__}")
    if len(counters) > limits.max_entries:
        raise WireError("too_large", f"{what}: at most {limits.max_entries} entries")
    for name, value in counters.items():
        _check_text(name, f"{what} key", limits)
        if nested and isinstance(value, dict):
            _check_counters(value, f"{what}[{name!r}]", limits, nested=False)
        else:
            _check_scalar(value, f"{what}[{name!r}]", limits)


def _check_status(m: Status, limits: WireLimits) -> None:
    _check_sender(m.sender)
    _check_counters(m.counters, "counters", limits, nested=True)


def _check_stats(m: Stats, limits: WireLimits) -> None:
    _check_sender(m.sender)
    if not isinstance(m.values, dict):
        raise WireError("bad_type", f"values: expected a map, got {type(m.values).__name__}")
    if len(m.values) > limits.max_entries:
        raise WireError("too_large", f"values: at most {limits.max_entries} entries")
    for name, value in m.values.items():
        _check_text(name, "values key", limits)
        _check_float(value, f"values[{name!r}]")


# ---------------------------------------------------------------------------------------------
# msgpack maps


def _pack_array(array: np.ndarray) -> dict[str, Any]:
    wire_dtype = array.dtype.newbyteorder("<")
    name = _DTYPE_NAMES.get(wire_dtype)
    if name is None:
        raise WireError("bad_dtype", f"cannot send dtype {array.dtype}")
    contiguous = np.ascontiguousarray(array, dtype=wire_dtype)
    return {"dtype": name, "shape": list(contiguous.shape),
            "data": memoryview(contiguous.reshape(-1).view(np.uint8))}


def _unpack_array(obj: Any, what: str) -> np.ndarray:
    if not isinstance(obj, dict):
        raise WireError("bad_type", f"{what}: expected an array map, got {type(obj).__name__}")
    for key in ("dtype", "shape", "data"):
        if key not in obj:
            raise WireError("missing_field", f"{what}.{key}")
    dtype = _DTYPES.get(obj["dtype"]) if isinstance(obj["dtype"], str) else None
    if dtype is None:
        raise WireError("bad_dtype", f"{what}: dtype {str(obj['dtype'])[:40]!r} is not one of "
                                     f"{', '.join(_DTYPES)}")
    shape = obj["shape"]
    if not isinstance(shape, list) or len(shape) > 8 or not all(
            isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= _INT64_MAX
            for d in shape):
        raise WireError("bad_shape", f"{what}: shape must be a list of at most 8 sizes >= 0")
    data = obj["data"]
    if not isinstance(data, bytes):
        raise WireError("bad_type", f"{what}.data: expected bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise WireError("bad_shape", f"{what}: shape {tuple(shape)} of {obj['dtype']} needs "
                                     f"{expected} bytes, got {len(data)}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _get(m: Mapping[str, Any], key: str) -> Any:
    if key not in m:
        raise WireError("missing_field", key)
    return m[key]


def _array_field(m: Mapping[str, Any], key: str) -> np.ndarray:
    return _unpack_array(_get(m, key), key)


def _array_map(m: Mapping[str, Any], key: str, limits: WireLimits) -> dict[str, np.ndarray]:
    arrays = _get(m, key)
    if not isinstance(arrays, dict):
        raise WireError("bad_type", f"{key}: expected a map, got {type(arrays).__name__}")
    if len(arrays) > limits.max_entries:
        raise WireError("too_large", f"{key}: at most {limits.max_entries} entries")
    return {_check_text(name, f"{key} key", limits): _unpack_array(obj, f"{key}[{name!r}]")
            for name, obj in arrays.items()}


@dataclass(frozen=True)
class _Kind:
    name: str
    cls: type
    check: Callable[[Any, WireLimits], None]
    to_map: Callable[[Any], dict[str, Any]]
    from_map: Callable[[Mapping[str, Any], Sender, WireLimits], Any]


_ARRAYS_D1 = ("frames", "action", "goal", "intrinsic", "extrinsic", "goal_reached", "terminal")
_ARRAYS_D2 = ("s0", "goal", "F", "sN", "terminal", "steps")

_KINDS: tuple[_Kind, ...] = (
    _Kind("d1_segment", D1Segment, _check_d1_segment,
          lambda m: {"actor": m.actor, "episode": m.episode, "first_step": m.first_step,
                     "episode_end": m.episode_end,
                     **{name: _pack_array(getattr(m, name)) for name in _ARRAYS_D1}},
          lambda m, s, lim: D1Segment(
              s, _get(m, "actor"), _get(m, "episode"), _get(m, "first_step"),
              *(_array_field(m, name) for name in _ARRAYS_D1), _get(m, "episode_end"))),
    _Kind("d2_transitions", D2Transitions, _check_d2_transitions,
          lambda m: {name: _pack_array(getattr(m, name)) for name in _ARRAYS_D2},
          lambda m, s, lim: D2Transitions(s, *(_array_field(m, name) for name in _ARRAYS_D2))),
    _Kind("sample_request", SampleRequest, _check_sample_request,
          lambda m: {"table": m.table, "batch_size": m.batch_size, "request_id": m.request_id},
          lambda m, s, lim: SampleRequest(s, _get(m, "table"), _get(m, "batch_size"),
                                          _get(m, "request_id"))),
    _Kind("sample_reply", SampleReply, _check_sample_reply,
          lambda m: {"table": m.table, "request_id": m.request_id,
                     "batch": {k: _pack_array(a) for k, a in m.batch.items()}},
          lambda m, s, lim: SampleReply(s, _get(m, "table"), _get(m, "request_id"),
                                        _array_map(m, "batch", lim))),
    _Kind("not_ready", NotReady, _check_not_ready,
          lambda m: {"table": m.table, "request_id": m.request_id, "reason": m.reason},
          lambda m, s, lim: NotReady(s, _get(m, "table"), _get(m, "request_id"),
                                     _get(m, "reason"))),
    _Kind("priority_update", PriorityUpdate, _check_priority_update,
          lambda m: {"table": m.table, "indices": _pack_array(m.indices),
                     "priorities": _pack_array(m.priorities)},
          lambda m, s, lim: PriorityUpdate(s, _get(m, "table"), _array_field(m, "indices"),
                                           _array_field(m, "priorities"))),
    _Kind("params", Params, _check_params,
          lambda m: {"version": m.version, "epsilon2": m.epsilon2, "phase": m.phase,
                     "env_steps": m.env_steps, "updates": m.updates,
                     "arrays": {k: _pack_array(a) for k, a in m.arrays.items()}},
          lambda m, s, lim: Params(s, _get(m, "version"), _array_map(m, "arrays", lim),
                                   _get(m, "epsilon2"), _get(m, "phase"), _get(m, "env_steps"),
                                   _get(m, "updates"))),
    _Kind("status", Status, _check_status,
          lambda m: {"counters": m.counters},
          lambda m, s, lim: Status(s, _get(m, "counters"))),
    _Kind("stats", Stats, _check_stats,
          lambda m: {"values": m.values},
          lambda m, s, lim: Stats(s, _get(m, "values"))),
)
_BY_NAME = {kind.name: kind for kind in _KINDS}
_BY_CLASS = {kind.cls: kind for kind in _KINDS}
KINDS = tuple(_BY_NAME)


def encode(message: Message, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    """Check a message and pack it; raises WireError for anything a receiver would refuse."""
    kind = _BY_CLASS.get(type(message))
    if kind is None:
        raise WireError("bad_kind", f"cannot encode {type(message).__name__}")
    kind.check(message, limits)
    sender = message.sender
    body = {"v": SCHEMA_VERSION, "kind": kind.name, "run": sender.run, "role": sender.role,
            "id": sender.id, **kind.to_map(message)}
    try:
        payload = msgpack.packb(body, use_bin_type=True)
    except (TypeError, OverflowError, ValueError) as error:
        raise WireError("bad_type", f"{kind.name}: {error}") from None
    if len(payload) > limits.max_payload:
        raise WireError("too_large", f"{kind.name} of {len(payload)} bytes exceeds the limit of "
                                     f"{limits.max_payload}")
    return payload


def _unpack(payload: Payload, limits: WireLimits) -> dict[str, Any]:
    if len(payload) > limits.max_payload:
        raise WireError("too_large", f"{len(payload)} bytes exceeds the limit of "
                                     f"{limits.max_payload}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_ext_len=0,
                               use_list=True)
    except msgpack.ExtraData:
        raise WireError("not_msgpack", "bytes after the end of the message") from None
    except msgpack.StackError:
        raise WireError("not_msgpack", "nested too deeply") from None
    except msgpack.FormatError:
        raise WireError("not_msgpack", "not a msgpack encoding") from None
    except UnicodeDecodeError:
        raise WireError("not_msgpack", "a string is not valid UTF-8") from None
    except ValueError as error:
        text = str(error)
        if "incomplete" in text:
            raise WireError("truncated", "the message ends early") from None
        if "max_ext_len" in text:
            raise WireError("bad_type", "msgpack extension types are refused") from None
        if "exceeds max_" in text:  # a declared length beyond the bytes received
            raise WireError("truncated", "a length runs past the end of the message") from None
        raise WireError("not_msgpack", text[:120]) from None
    except Exception as error:  # msgpack raises a few more kinds on hostile input
        raise WireError("not_msgpack", f"{type(error).__name__}: {str(error)[:120]}") from None
    if not isinstance(body, dict):
        raise WireError("bad_type", f"a message is a map, got {type(body).__name__}")
    return body


def decode(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> Message:
    """Parse and validate any message; raises WireError (never anything else) when it fails."""
    return _decode(payload, limits, None)


def _decode(payload: Payload, limits: WireLimits, expected: type | None) -> Any:
    body = _unpack(payload, limits)
    version = _get(body, "v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError("bad_version", f"schema version {str(version)[:20]}, this build reads "
                                       f"{SCHEMA_VERSION}")
    kind_name = _get(body, "kind")
    kind = _BY_NAME.get(kind_name) if isinstance(kind_name, str) else None
    if kind is None:
        raise WireError("bad_kind", f"unknown kind {str(kind_name)[:40]!r}: expected one of "
                                    f"{', '.join(KINDS)}")
    if expected is not None and kind.cls is not expected:
        raise WireError("bad_kind", f"expected {_BY_CLASS[expected].name}, got {kind.name}")
    sender = Sender(_get(body, "run"), _get(body, "role"), _get(body, "id"))
    try:
        message = kind.from_map(body, sender, limits)
    except (TypeError, OverflowError) as error:
        raise WireError("bad_type", f"{kind.name}: {str(error)[:120]}") from None
    kind.check(message, limits)
    return message


def _decode_as(payload: Payload, cls: type, limits: WireLimits) -> Any:
    return _decode(payload, limits, cls)


def _encode_as(message: Any, cls: type, limits: WireLimits) -> bytes:
    if type(message) is not cls:
        raise WireError("bad_kind", f"expected a {cls.__name__}, got {type(message).__name__}")
    return encode(message, limits)



def encode_d1_segment(message: D1Segment, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, D1Segment, limits)


def decode_d1_segment(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> D1Segment:
    return _decode_as(payload, D1Segment, limits)


def encode_d2_transitions(message: D2Transitions, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, D2Transitions, limits)


def decode_d2_transitions(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> D2Transitions:
    return _decode_as(payload, D2Transitions, limits)


def encode_sample_request(message: SampleRequest, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, SampleRequest, limits)


def decode_sample_request(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> SampleRequest:
    return _decode_as(payload, SampleRequest, limits)


def encode_sample_reply(message: SampleReply, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, SampleReply, limits)


def decode_sample_reply(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> SampleReply:
    return _decode_as(payload, SampleReply, limits)


def encode_not_ready(message: NotReady, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, NotReady, limits)


def decode_not_ready(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> NotReady:
    return _decode_as(payload, NotReady, limits)


def encode_priority_update(message: PriorityUpdate,
                           limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, PriorityUpdate, limits)


def decode_priority_update(payload: Payload,
                           limits: WireLimits = DEFAULT_LIMITS) -> PriorityUpdate:
    return _decode_as(payload, PriorityUpdate, limits)


def encode_params(message: Params, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, Params, limits)


def decode_params(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> Params:
    return _decode_as(payload, Params, limits)


def encode_status(message: Status, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, Status, limits)


def decode_status(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> Status:
    return _decode_as(payload, Status, limits)


def encode_stats(message: Stats, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    return _encode_as(message, Stats, limits)


def decode_stats(payload: Payload, limits: WireLimits = DEFAULT_LIMITS) -> Stats:
    return _decode_as(payload, Stats, limits)
