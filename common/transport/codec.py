"""The wire codec: every message crossing Zenoh is packed here, and checked here on arrival.

msgpack only, never pickle: a payload from the network can at worst be rejected, never run
code. A message is a map with the schema version `v`, its `kind` and the sender's `run`, `role`
and `id`; an ndarray travels as `{dtype, shape, data}` with its bytes raw and little-endian and
is decoded with `np.frombuffer` (a read-only view, no copy). Decoding is the trust boundary:
size before parsing, then version, kind, names, dtypes, shapes against the run's `Shapes`,
value ranges. A failure is a `WireError` whose `reason` is a short word fit for a counter; what
passes is a typed message that nothing downstream checks again. Encoding packs what it is given.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from hdqn.common.transport.messages import (
    BATCH_TYPES,
    SCHEMA_VERSION,
    TABLES,
    D1Batch,
    D1Segment,
    D2Batch,
    D2Transitions,
    FrameRefs,
    Message,
    NotReady,
    Params,
    ParamsPart,
    PriorityUpdate,
    ReplayProgress,
    SampleReply,
    SampleRequest,
    Sender,
    Shapes,
    SharedSampleReply,
    Stats,
    Status,
    columns,
)
from hdqn.common.transport.shared_tables import ANY_WINDOW, most_frame_rows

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
    """What a receiver accepts. Data kinds (segments, transitions, batches) are checked against
    `shapes`; a receiver without shapes takes only the other kinds."""

    shapes: Shapes | None = None
    max_payload: int = 64 * 2**20
    max_segment_steps: int = 1000  # the bound of actor.segment_steps
    max_batch: int = 4096
    max_batches: int = 64  # batches one same-host sample answer may hold
    max_text: int = 256
    max_entries: int = 1024

    @classmethod
    def of_run(cls, shapes: Shapes, max_message_mib: int) -> WireLimits:
        """What a process of a run accepts: its domain's shapes, `zenoh.max_message_mib`."""
        return cls(shapes, max_payload=max_message_mib * 2**20)

    def need_shapes(self, kind: str) -> Shapes:
        if self.shapes is None:
            raise WireError("bad_kind", f"this process takes no {kind} messages")
        return self.shapes


DEFAULT_LIMITS = WireLimits()
Payload = bytes | bytearray | memoryview


# ---------------------------------------------------------------------------------------------
# reading one field of a decoded map


def _get(m: Mapping[str, Any], key: str) -> Any:
    if key not in m:
        raise WireError("missing_field", key)
    return m[key]


def _name(value: Any, what: str) -> str:
    if not isinstance(value, str):
        raise WireError("bad_type", f"{what}: expected a string, got {type(value).__name__}")
    if not _NAME.match(value):
        raise WireError("bad_name", f"{what}: expected 1-64 of [A-Za-z0-9_.-], got {value[:80]!r}")
    return value


def _int(m: Mapping[str, Any], key: str, lo: int = 0, hi: int = _INT64_MAX) -> int:
    value = _get(m, key)
    if not isinstance(value, int) or isinstance(value, bool):
        raise WireError("bad_type", f"{key}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise WireError("out_of_range", f"{key}: expected {lo}..{hi}, got {value}")
    return value


def _float(m: Mapping[str, Any], key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    value = _get(m, key)
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise WireError("bad_type", f"{key}: expected a number, got {type(value).__name__}")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise WireError("out_of_range", f"{key}: expected a finite number in [{lo}, {hi}], "
                                        f"got {value}")
    return float(value)


def _bool(m: Mapping[str, Any], key: str) -> bool:
    value = _get(m, key)
    if not isinstance(value, bool):
        raise WireError("bad_type", f"{key}: expected a boolean, got {type(value).__name__}")
    return value


def _text(value: Any, what: str, limits: WireLimits) -> str:
    if not isinstance(value, str):
        raise WireError("bad_type", f"{what}: expected a string, got {type(value).__name__}")
    if len(value) > limits.max_text:
        raise WireError("too_large", f"{what}: at most {limits.max_text} characters, "
                                     f"got {len(value)}")
    return value


def _table(m: Mapping[str, Any]) -> str:
    value = _get(m, "table")
    if value not in TABLES:
        raise WireError("out_of_range", f"table: expected one of {', '.join(TABLES)}, "
                                        f"got {str(value)[:40]!r}")
    return value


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
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    if array.dtype == np.bool_ and array.size and array.view(np.uint8).max() > 1:
        raise WireError("out_of_range", f"{what}: booleans must be 0 or 1")
    return array


def _array(m: Mapping[str, Any], key: str, dtype: str,
           shape: tuple[int | None, ...]) -> np.ndarray:
    """The array under `key`, of exactly `dtype`, whose shape matches (None: any length)."""
    array = _unpack_array(_get(m, key), key)
    if _DTYPE_NAMES[array.dtype] != dtype:
        raise WireError("bad_dtype", f"{key}: expected {dtype}, got {array.dtype}")
    if array.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(array.shape, shape, strict=True)):
        wanted = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise WireError("bad_shape", f"{key}: expected shape {wanted}, got {array.shape}")
    return array


def _count(n: int, what: str, hi: int) -> int:
    if not 1 <= n <= hi:
        raise WireError("out_of_range", f"{what}: expected 1..{hi} items, got {n}")
    return n


def _items(m: Mapping[str, Any], record: type, shapes: Shapes, what: str, hi: int) -> int:
    """How many items a record's message holds, read from its first column."""
    first = columns(record)[0]
    array = _array(m, first.name, first.dtype, (None, *first.item_shape(shapes.dims)))
    return _count(array.shape[0], what, hi)


def _columns(m: Mapping[str, Any], record: type, n: int, shapes: Shapes | None = None,
             frame_rows: int = 0) -> dict[str, np.ndarray]:
    """Every column of `record`, n items each, checked against its declaration."""
    dims = shapes.dims if shapes else {}
    bounds = {"frame_rows": frame_rows}
    if shapes:
        bounds.update(n_actions=shapes.n_actions, n_goals=shapes.n_goals)
    found = {}
    for spec in columns(record):
        array = _array(m, spec.name, spec.dtype, (n, *spec.item_shape(dims)))
        problem = spec.violation(array, bounds)
        if problem:
            raise WireError("out_of_range", problem)
        found[spec.name] = array
    return found


def _finite(array: np.ndarray, what: str) -> np.ndarray:
    if array.size and not np.isfinite(array).all():
        raise WireError("out_of_range", f"{what}: values must be finite")
    return array


def _map(m: Mapping[str, Any], key: str, limits: WireLimits) -> Mapping[str, Any]:
    value = _get(m, key)
    if not isinstance(value, dict):
        raise WireError("bad_type", f"{key}: expected a map, got {type(value).__name__}")
    if len(value) > limits.max_entries:
        raise WireError("too_large", f"{key}: at most {limits.max_entries} entries")
    return value


def _scalar(value: Any, what: str, limits: WireLimits) -> Any:
    if isinstance(value, str):
        return _text(value, what, limits)
    if isinstance(value, float) and math.isnan(value):
        raise WireError("out_of_range", f"{what}: NaN")
    if not isinstance(value, (int, float, bool)):
        raise WireError("bad_type", f"{what}: expected a number or string, "
                                    f"got {type(value).__name__}")
    return value


def _counters(value: Mapping[str, Any], what: str, limits: WireLimits,
              nested: bool) -> dict[str, Any]:
    counters = {}
    for name, item in value.items():
        _text(name, f"{what} key", limits)
        if nested and isinstance(item, dict):
            if len(item) > limits.max_entries:
                raise WireError("too_large", f"{what}[{name!r}]: at most {limits.max_entries}")
            counters[name] = _counters(item, f"{what}[{name!r}]", limits, nested=False)
        else:
            counters[name] = _scalar(item, f"{what}[{name!r}]", limits)
    return counters


# ---------------------------------------------------------------------------------------------
# each kind: to a map, and from a checked map


def _pack_array(array: np.ndarray) -> dict[str, Any]:
    wire_dtype = array.dtype.newbyteorder("<")
    name = _DTYPE_NAMES.get(wire_dtype)
    if name is None:
        raise WireError("bad_dtype", f"cannot send dtype {array.dtype}")
    contiguous = np.ascontiguousarray(array, dtype=wire_dtype)
    return {"dtype": name, "shape": list(contiguous.shape),
            "data": memoryview(contiguous.reshape(-1).view(np.uint8))}


def _fields(message: Any, names: tuple[str, ...]) -> dict[str, Any]:
    packed = {}
    for name in names:
        value = getattr(message, name)
        packed[name] = _pack_array(value) if isinstance(value, np.ndarray) else value
    return packed


def _wire_fields(record: type, *others: str) -> tuple[str, ...]:
    return (*others, *(spec.name for spec in columns(record)))


_D1_SEGMENT = _wire_fields(D1Segment, "episode", "first_step", "frames", "episode_end")
_D2_TRANSITIONS = _wire_fields(D2Transitions)
_BATCH_FIELDS = {"d1": _wire_fields(D1Batch, "frames"), "d2": _wire_fields(D2Batch, "frames")}
_REFS_FIELDS = _wire_fields(FrameRefs)
_PRIORITY_FIELDS = _wire_fields(PriorityUpdate)


def _d1_segment(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> D1Segment:
    shapes = limits.need_shapes("d1_segment")
    n = _items(m, D1Segment, shapes, "action (steps in the segment)", limits.max_segment_steps)
    first_step = _int(m, "first_step")
    return D1Segment(
        sender=sender, episode=_int(m, "episode"), first_step=first_step,
        frames=_array(m, "frames", "uint8", (n + (first_step == 0), *shapes.frame)),
        episode_end=_bool(m, "episode_end"), **_columns(m, D1Segment, n, shapes))


def _d2_transitions(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> D2Transitions:
    shapes = limits.need_shapes("d2_transitions")
    n = _items(m, D2Transitions, shapes, "goal (transitions in the batch)", limits.max_batch)
    return D2Transitions(sender=sender, **_columns(m, D2Transitions, n, shapes))


def _batch(m: Mapping[str, Any], table: str, limits: WireLimits) -> D1Batch | D2Batch:
    shapes = limits.need_shapes(f"{table} batch")
    record = BATCH_TYPES[table]
    n = _items(m, record, shapes, f"batch of {table}", limits.max_batch)
    frames = _array(m, "frames", "uint8", (None, *shapes.frame))
    rows = _count(frames.shape[0], "frames",
                  most_frame_rows(table, shapes, limits.max_batch, ANY_WINDOW))
    return record(frames=frames, **_columns(m, record, n, shapes, rows))


def _packed_progress(progress: ReplayProgress) -> dict[str, int]:
    return {"incarnation": progress.incarnation, "env_steps": progress.env_steps}


def _progress(m: Mapping[str, Any]) -> ReplayProgress:
    progress = _get(m, "progress")
    if not isinstance(progress, dict):
        raise WireError("bad_type", f"progress: expected a map, got {type(progress).__name__}")
    return ReplayProgress(_int(progress, "incarnation"), _int(progress, "env_steps"))


def _sample_reply(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> SampleReply:
    table = _table(m)
    batch = _get(m, "batch")
    if not isinstance(batch, dict):
        raise WireError("bad_type", f"batch: expected a map, got {type(batch).__name__}")
    return SampleReply(sender, _int(m, "request_id"), _progress(m),
                       _batch(batch, table, limits))


def _shared_sample_reply(m: Mapping[str, Any], sender: Sender,
                         limits: WireLimits) -> SharedSampleReply:
    table = _table(m)
    shapes = limits.need_shapes(f"{table} batch")
    record = BATCH_TYPES[table]
    counts = _array(m, "frame_counts", "int64", (None,))
    parts = _count(len(counts), "frame_counts (batches)", limits.max_batches)
    n = _items(m, record, shapes, f"batches of {table}", limits.max_batch * parts)
    if n % parts:
        raise WireError("bad_shape", f"{n} items do not make {parts} batches of one size")
    slots = _array(m, "slots", "int64", (None,)).shape[0]
    size = n // parts  # D1: at most each item's stack and its window's end; D2: one slot each
    per_batch = (1, most_frame_rows(table, shapes, size, ANY_WINDOW)) if table == "d1" \
        else (size, size)
    if int(counts.min()) < per_batch[0] or int(counts.max()) > per_batch[1] \
            or int(counts.sum()) != slots:
        raise WireError("out_of_range", f"frame_counts: expected {parts} counts in "
                                        f"{per_batch[0]}..{per_batch[1]} summing to {slots}")
    rows = int(counts.max()) if table == "d1" else 2 * size * shapes.stack
    items = _columns(m, record, n, shapes, rows)
    if table == "d1":  # each batch's rows index its own frames
        limit = np.repeat(counts, size)[:, None]
        if not all((items[name] < limit).all() for name in ("state", "next_state")):
            raise WireError("out_of_range", "state rows beyond their batch's frames")
    return SharedSampleReply(
        sender, _int(m, "request_id"), _progress(m), table, _text(_get(m, "file"), "file", limits),
        _int(m, "token"), FrameRefs(**_columns(m, FrameRefs, slots)), items, counts)


def _params(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> Params:
    arrays = {}
    for name, obj in _map(m, "arrays", limits).items():
        what = f"arrays[{str(name)[:60]!r}]"
        array = _unpack_array(obj, what)
        if _DTYPE_NAMES[array.dtype] not in ("float32", "float16"):
            raise WireError("bad_dtype", f"{what}: expected float32 or float16, got {array.dtype}")
        arrays[_text(name, "array name", limits)] = _finite(array, what)
    return Params(sender, _int(m, "version"), arrays, _float(m, "epsilon", 0.0, 1.0),
                  _int(m, "phase"), _int(m, "env_steps"), _int(m, "updates"))


def _params_part(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> ParamsPart:
    size = _int(m, "size", 1, limits.max_payload)
    parts = _int(m, "parts", 1, size)
    data = _get(m, "data")
    if not isinstance(data, bytes):
        raise WireError("bad_type", f"data: expected bytes, got {type(data).__name__}")
    if not 1 <= len(data) <= size:
        raise WireError("bad_shape", f"data: expected 1..{size} bytes, got {len(data)}")
    return ParamsPart(sender, _int(m, "version"), _int(m, "part", 0, parts - 1), parts, size,
                      data)


def _stats(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> Stats:
    values = {}
    for name, value in _map(m, "values", limits).items():
        values[_text(name, "values key", limits)] = _float({name: value}, name)
    return Stats(sender, values)


@dataclass(frozen=True)
class _Kind:
    name: str
    cls: type
    to_map: Callable[[Any], dict[str, Any]]
    from_map: Callable[[Mapping[str, Any], Sender, WireLimits], Any]


_KINDS: tuple[_Kind, ...] = (
    _Kind("d1_segment", D1Segment, lambda m: _fields(m, _D1_SEGMENT), _d1_segment),
    _Kind("d2_transitions", D2Transitions, lambda m: _fields(m, _D2_TRANSITIONS),
          _d2_transitions),
    _Kind("sample_request", SampleRequest,
          lambda m: {"table": m.table, "batch_size": m.batch_size, "request_id": m.request_id,
                     "host": m.host, "count": m.count},
          lambda m, s, lim: SampleRequest(s, _table(m), _int(m, "batch_size", 1, lim.max_batch),
                                          _int(m, "request_id"),
                                          _text(m.get("host", ""), "host", lim),
                                          _int({"count": m.get("count", 1)}, "count", 1,
                                               lim.max_batches))),
    _Kind("sample_reply", SampleReply,
          lambda m: {"table": m.table, "request_id": m.request_id,
                     "progress": _packed_progress(m.progress),
                     "batch": _fields(m.batch, _BATCH_FIELDS[m.table])},
          _sample_reply),
    _Kind("shared_sample_reply", SharedSampleReply,
          lambda m: {"table": m.table, "request_id": m.request_id, "file": m.file,
                     "token": m.token, "progress": _packed_progress(m.progress),
                     "frame_counts": _pack_array(m.frame_counts),
                     **_fields(m.refs, _REFS_FIELDS),
                     **{k: _pack_array(v) for k, v in m.items.items()}},
          _shared_sample_reply),
    _Kind("not_ready", NotReady,
          lambda m: {"table": m.table, "request_id": m.request_id, "reason": m.reason,
                     "progress": _packed_progress(m.progress)},
          lambda m, s, lim: NotReady(s, _table(m), _int(m, "request_id"), _progress(m),
                                     _text(_get(m, "reason"), "reason", lim))),
    _Kind("priority_update", PriorityUpdate,
          lambda m: {"table": m.table, **_fields(m, _PRIORITY_FIELDS)},
          lambda m, s, lim: _priority_update(m, s, lim)),
    _Kind("params", Params,
          lambda m: {"version": m.version, "epsilon": m.epsilon, "phase": m.phase,
                     "env_steps": m.env_steps, "updates": m.updates,
                     "arrays": {k: _pack_array(a) for k, a in m.arrays.items()}},
          _params),
    _Kind("params_part", ParamsPart,
          lambda m: {"version": m.version, "part": m.part, "parts": m.parts, "size": m.size,
                     "data": m.data},
          _params_part),
    _Kind("status", Status, lambda m: {"counters": m.counters},
          lambda m, s, lim: Status(s, _counters(_map(m, "counters", lim), "counters", lim,
                                                nested=True))),
    _Kind("stats", Stats, lambda m: {"values": m.values}, _stats),
)


def _priority_update(m: Mapping[str, Any], sender: Sender, limits: WireLimits) -> PriorityUpdate:
    table = _table(m)
    n = _count(_array(m, "indices", "int64", (None,)).shape[0], "indices", limits.max_batch)
    return PriorityUpdate(sender, table, **_columns(m, PriorityUpdate, n))


_BY_NAME = {kind.name: kind for kind in _KINDS}
_BY_CLASS = {kind.cls: kind for kind in _KINDS}
KINDS = tuple(_BY_NAME)


def kind_of(message_type: type) -> str:
    """The wire name of a message class (for counters and log lines)."""
    return _BY_CLASS[message_type].name


def encode(message: Message, limits: WireLimits = DEFAULT_LIMITS) -> bytes:
    """Pack a message; WireError only when it cannot be packed or exceeds the size limit."""
    kind = _BY_CLASS.get(type(message))
    if kind is None:
        raise WireError("bad_kind", f"cannot encode {type(message).__name__}")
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


def decode(payload: Payload, limits: WireLimits = DEFAULT_LIMITS,
           expected: type | tuple[type, ...] | None = None) -> Any:
    """Parse and check a message (of one of the `expected` classes, when given); raises
    WireError, never anything else, when it cannot be accepted."""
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
    wanted = (expected,) if isinstance(expected, type) else expected
    if wanted is not None and kind.cls not in wanted:
        names = " or ".join(_BY_CLASS[cls].name for cls in wanted)
        raise WireError("bad_kind", f"expected {names}, got {kind.name}")
    sender = Sender(*(_name(_get(body, part), part) for part in ("run", "role", "id")))
    try:
        return kind.from_map(body, sender, limits)
    except (TypeError, OverflowError) as error:
        raise WireError("bad_type", f"{kind.name}: {str(error)[:120]}") from None


def batch_nbytes(shapes: Shapes, table: str, batch_size: int, n_step: int = 1) -> int:
    """The most bytes a reply's arrays take, to refuse a request whose reply would be too big
    (D1's windows of `n_step` steps)."""
    frames = most_frame_rows(table, shapes, batch_size, n_step)
    per_item = sum(np.dtype(_DTYPES[spec.dtype]).itemsize
                   * math.prod(spec.item_shape(shapes.dims))
                   for spec in columns(BATCH_TYPES[table]))
    return frames * math.prod(shapes.frame) + batch_size * per_item
