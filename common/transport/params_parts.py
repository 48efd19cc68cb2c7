"""A parameter broadcast crosses in parts of at most PART_BYTES, never as one message.

A Zenoh router reassembles each message it forwards before sending it on, so a broadcast of
two Nature CNNs (13.5 MB) sent whole was held whole by every router on its way: a router of
20 MiB swung by one or two broadcasts between samples (docs/operations.md). Cut into parts of
1 MiB, a router holds a part or two at a time. The learner cuts its encoded `Params` with
`split_params` and answers `params/latest` with the same parts; an actor's `ParamsAssembler`
joins them, in any order, and decodes the whole once: the checks of `Params` run on the
whole, as before.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

from hdqn.common.transport import codec
from hdqn.common.transport.messages import Params, ParamsPart, Sender

PART_BYTES = 2**20
ASSEMBLING = 2  # broadcasts joined at once: a new one and one a slow path still delivers


def split_params(message: Params, limits: codec.WireLimits = codec.DEFAULT_LIMITS,
                 part_bytes: int = PART_BYTES) -> list[bytes]:
    """The encoded parts of one broadcast, in order."""
    return cut_into_parts(codec.encode(message, limits), message.sender, message.version,
                          limits, part_bytes)


def cut_into_parts(whole: bytes, sender: Sender, version: int,
                   limits: codec.WireLimits = codec.DEFAULT_LIMITS,
                   part_bytes: int = PART_BYTES) -> list[bytes]:
    """The parts of an encoded broadcast; (sender, version) tells them from other
    broadcasts' parts."""
    count = -(-len(whole) // part_bytes)
    return [codec.encode(ParamsPart(sender, version, index, count, len(whole),
                                    whole[index * part_bytes:(index + 1) * part_bytes]), limits)
            for index in range(count)]


class _Assembly:
    def __init__(self, part: ParamsPart) -> None:
        self.parts, self.size = part.parts, part.size
        self.pieces: dict[int, bytes] = {}
        self.held = 0  # bytes, never more than size


class ParamsAssembler:
    """Joins broadcasts from their parts (any thread). At most ASSEMBLING broadcasts wait for
    parts, each holding at most the size it announced, so at most ASSEMBLING times
    `limits.max_payload` bytes are held: a part of a newer broadcast drops the broadcast
    touched longest ago (counted in `incomplete`); a broadcast cut by a partition is then
    replaced by the next."""

    def __init__(self, limits: codec.WireLimits) -> None:
        self.limits = limits
        self.incomplete = 0
        self._assembling: OrderedDict[tuple[Sender, int], _Assembly] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, payload: codec.Payload) -> Params | None:
        """The broadcast this part completes, None while parts are missing; WireError for a
        part, or a whole, that cannot be accepted."""
        part = codec.decode(payload, self.limits, ParamsPart)
        key = (part.sender, part.version)
        with self._lock:
            assembly = self._assembling.setdefault(key, _Assembly(part))
            self._assembling.move_to_end(key)  # touched last
            if (assembly.parts, assembly.size) != (part.parts, part.size):
                raise codec.WireError("out_of_range", f"part {part.part} says {part.parts} parts "
                                      f"of {part.size} bytes, its broadcast's first said "
                                      f"{assembly.parts} of {assembly.size}")
            held = assembly.held + len(part.data) - len(assembly.pieces.get(part.part, b""))
            if held > assembly.size:
                raise codec.WireError("too_large", f"parts beyond the {assembly.size} bytes "
                                      "announced")
            assembly.pieces[part.part], assembly.held = part.data, held
            if len(assembly.pieces) < assembly.parts:
                while len(self._assembling) > ASSEMBLING:
                    self._assembling.popitem(last=False)
                    self.incomplete += 1
                return None
            del self._assembling[key]
        whole = b"".join(assembly.pieces[index] for index in range(assembly.parts))
        if len(whole) != assembly.size:
            raise codec.WireError("bad_shape", f"{assembly.parts} parts of {len(whole)} bytes, "
                                  f"announced {assembly.size}")
        return codec.decode(whole, self.limits, Params)

    def forget(self) -> None:
        """Drop the broadcasts being joined: a learner that (re)joins may count its versions
        again from a checkpoint, and none of its parts may be joined with its predecessor's."""
        with self._lock:
            self.incomplete += len(self._assembling)
            self._assembling.clear()
