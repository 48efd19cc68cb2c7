"""A live `--profile test` run without access control, against lies and garbage from outside.

One run (router, replay server, learner, actor-0; `started_run` of test_faults) is shared by
the module. An outside session captures genuine messages of each kind and then

- re-publishes a genuine parameter broadcast with version 2**40: the actor must come back to
  the live learner's versions and go on following them;
- publishes mutated copies (byte flips, truncations, fields removed or retyped, huge and
  negative integers, NaN, wrong shapes that are self-consistent) on each kind's key, sends
  mutated sample requests as query payloads, and answers the learner's sample queries and
  status queries with mutated replies: every process stays up, the learner keeps updating,
  each mutation is rejected and counted by the reason it must be, and D1 and D2 hold exactly
  what the genuine actor sent.

What is sent are mutations a receiver can tell from genuine data: those the codec refuses,
D1 segments that repeat steps the actor already sent (valid on the wire, refused by D1's
episode continuity as "inconsistent"), and messages of another run. A mutation that decodes
to a valid new episode, D2 batch, stats message or sample request is a forgery only
authentication stops (test_secure.py): it is left out, except on `params`, where every
mutation is sent (a valid one with a huge version is what must not freeze the actor), each a
mutated whole broadcast cut into parts as the learner cuts its own (a part's own checks are
test_params_parts.py's).

"Only genuine data" is checked by counts, which is sound here because every step and
transition has one sender: at one instant (the actor's counters read before and after the
replay server's, and equal) the steps D1 inserted equal the steps actor-0 sent, all under its
id, and the transitions D2 inserted equal those it sent; and the rejections added equal the
predicted ones exactly, so no genuine message was refused and no mutation was stored.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    D1Segment,
    D2Transitions,
    Params,
    SampleReply,
    SampleRequest,
    Sender,
    Stats,
    Status,
)
from hdqn.common.transport.params_parts import ParamsAssembler, cut_into_parts, split_params
from hdqn.common.transport.session import (
    alive_members,
    declare_data_publisher,
    wait_for_subscribers,
)
from tests.conftest import wait_until
from tests.test_faults import DOMAIN, LiveRun, learner_updates, started_run

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("fuzz-live")]

RUN = "fuzzed"
KEYS = Keys(RUN)
ACTOR = "actor-0"
LEARNER = Sender(RUN, "learner", "0")
SEED = 13
# MiniGrid, as the faults' run: what is checked is the wire, whatever the game, and its
# broadcasts are small enough to mutate by the hundred.
CONFIG = load_config(None, [f"run.domain={DOMAIN[1]}"], "test")
LIMITS = codec.WireLimits.of_run(make_domain(CONFIG).shapes, CONFIG.zenoh.max_message_mib)
# Mutations sent per kind, every one of them, however long it takes;
# their rejections are then awaited for ACCOUNTED_S.
COUNTS = {"d1": 100, "d2": 100, "stats": 100, "sample": 80, "params": 10}
ACCOUNTED_S = 90.0
PROBE = b"\xc1"  # never valid msgpack: primes a publisher, counted as not_msgpack
EXTREMES = (2**63 - 1, 2**64 - 1, 2**40, -1, -2**63)
OTHER_TYPES = (None, "x", 1.5, -7, [], {}, b"\x00", True)
KIND_CLASS = {"d1": D1Segment, "d2": D2Transitions, "stats": Stats, "params": Params,
              "sample": SampleRequest}


@pytest.fixture(scope="module")
def fuzz_run(tmp_path_factory) -> Iterator[LiveRun]:
    # replay.pacing=throughput (the one live run in that mode): actors never wait for the
    # learner, so every kind of message to mutate streams by from the start.
    with started_run(tmp_path_factory.mktemp("fuzz"), RUN,
                     overrides=("replay.pacing=throughput",), options=DOMAIN) as run:
        yield run


def resynced_since(status: dict, before: dict) -> bool:
    """actor-0 has resynced since its counters `before` and follows the learner's versions."""
    actor, learner = status.get(f"actor/{ACTOR}", {}), status.get("learner/0", {})
    return (actor.get("resyncs", 0) > before["resyncs"]
            and before["param_version"] < actor.get("param_version", 2**63)
            <= learner.get("param_version", -1))


def alive(run: LiveRun) -> None:
    for (role, ident), process in run.running.items():
        assert process.poll() is None, f"{role}/{ident} exited; log:\n{run.log(role, ident)}"


def counters(run: LiveRun, role: str) -> dict[str, Any]:
    return next(iter(run.status(role).values()), {})


class Capture:
    """Genuine payloads of each kind, as they go by; for "params", whole broadcasts joined
    from their parts (mutations are made of the whole, and sent in parts)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.payloads: dict[str, list[bytes]] = collections.defaultdict(list)
        self._assembler = ParamsAssembler(LIMITS)
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(key, lambda sample, kind=kind: self._keep(kind, sample))
            for kind, key in (("d1", KEYS.d1_all), ("d2", KEYS.d2_all), ("params", KEYS.params),
                              ("stats", KEYS.stats_of("actor")))]

    def _keep(self, kind: str, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if kind == "params":
            joined = self._assembler.add(payload)
            if joined is None:
                return
            payload = codec.encode(joined, LIMITS)
        with self._lock:
            if len(self.payloads[kind]) < (3 if kind == "params" else 40):
                self.payloads[kind].append(payload)

    def enough(self) -> bool:
        with self._lock:
            return all(len(self.payloads[k]) >= n for k, n in
                       (("d1", 12), ("d2", 3), ("params", 1), ("stats", 3)))

    def close(self) -> dict[str, list[bytes]]:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        return dict(self.payloads)


@pytest.fixture(scope="module")
def captured(fuzz_run) -> dict[str, list[bytes]]:
    capture = Capture(fuzz_run.session)
    try:
        wait_until(capture.enough, 60, "genuine d1, d2, params and stats messages", every_s=0.2)
    finally:
        payloads = capture.close()
    request = SampleRequest(Sender(RUN, "learner", "fuzzer"), "d1", 32, 1)
    payloads["sample"] = [codec.encode(request),
                          codec.encode(dataclasses.replace(request, table="d2", batch_size=8))]
    replies = [r.ok.payload.to_bytes() for r in fuzz_run.session.get(
        KEYS.sample, payload=payloads["sample"][0], timeout=10) if r.ok is not None]
    payloads["sample_reply"] = [p for p in replies
                                if isinstance(codec.decode(p, LIMITS), SampleReply)]
    payloads["status"] = [r.ok.payload.to_bytes() for r in fuzz_run.session.get(
        KEYS.status("learner", "0"), timeout=5) if r.ok is not None]
    assert payloads["sample_reply"] and payloads["status"]
    return payloads


def test_every_status_reply_comes_on_its_own_processes_key(fuzz_run):
    members = set(alive_members(fuzz_run.session, KEYS))
    assert members == {("replay", "0"), ("learner", "0"), ("actor", ACTOR)}
    replies = [r.ok for r in fuzz_run.session.get(KEYS.status_of(), timeout=5,
                                                  consolidation=zenoh.ConsolidationMode.NONE)
               if r.ok is not None]
    named = set()
    for reply in replies:
        member = KEYS.parse_member(str(reply.key_expr), "status")
        sender = codec.decode(reply.payload.to_bytes(), expected=Status).sender
        assert (sender.run, sender.role, sender.id) == (RUN, *member)
        named.add(member)
    assert len(replies) == len(named) == len(members) and named == members
    assert set(fuzz_run.status()) == {f"{role}/{ident}" for role, ident in members}


def genuine_params(captured: dict[str, list[bytes]]) -> Params:
    return codec.decode(captured["params"][0], LIMITS, Params)


def test_a_forged_broadcast_with_a_huge_version_does_not_freeze_the_actor(fuzz_run, captured):
    forged = split_params(dataclasses.replace(genuine_params(captured), version=2**40), LIMITS)
    before = counters(fuzz_run, "actor")
    publisher = declare_data_publisher(fuzz_run.session, KEYS.params)
    try:
        assert wait_for_subscribers(publisher, 10)
        for _ in range(2):  # a first put just after matching can be lost (test_secure.py)
            for part in forged:
                publisher.put(part)
    finally:
        publisher.undeclare()
    # Taken, found ahead of the live learner (a resync), and left for the learner's versions.
    resynced = fuzz_run.wait_status("actor-0 resynced and back on the learner's versions",
                                    lambda s: resynced_since(s, before), 60)
    version = resynced[f"actor/{ACTOR}"]["param_version"]
    fuzz_run.wait_status("actor-0 following the next versions", lambda s: (
        version < s.get(f"actor/{ACTOR}", {}).get("param_version", 0)
        <= s.get("learner/0", {}).get("param_version", -1)), 30)
    alive(fuzz_run)


# --- mutations -------------------------------------------------------------------------------


def _leaves(tree: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    """(path, value) of every entry of nested maps, maps themselves included."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield (*path, key), value
            yield from _leaves(value, (*path, key))


def _replaced(tree: dict, path: tuple, value: Any, remove: bool = False) -> dict:
    """A copy of `tree` with the entry at `path` set (or removed); only the maps on the path
    are copied, so a 13 MB parameter message is not."""
    copy = dict(tree)
    if len(path) == 1:
        if remove:
            del copy[path[0]]
        else:
            copy[path[0]] = value
    else:
        copy[path[0]] = _replaced(copy[path[0]], path[1:], value, remove)
    return copy


def _is_array(value: Any) -> bool:
    return isinstance(value, dict) and {"dtype", "shape", "data"} <= set(value)


def _pick(rng: np.random.Generator, items: list) -> Any:
    return items[int(rng.integers(len(items)))]


def _reshaped(rng: np.random.Generator, array: dict) -> dict:
    """The array with a wrong shape whose data has exactly the bytes that shape needs."""
    shape = list(array["shape"])
    if shape and rng.random() < 0.7:
        axis = int(rng.integers(len(shape)))
        shape[axis] = max(0, shape[axis] + int(_pick(rng, [-1, 1, 2])))
    elif shape and rng.random() < 0.5:
        shape = shape[:-1]
    else:
        shape = [*shape, 1]
    itemsize = np.dtype(array["dtype"]).itemsize
    need = int(np.prod(shape, dtype=np.int64)) * itemsize
    data = array["data"] * (need // max(1, len(array["data"])) + 1) if need else b""
    return {**array, "shape": shape, "data": data[:need]}


def _with_nan(rng: np.random.Generator, body: dict) -> dict | None:
    floats = [(p, v) for p, v in _leaves(body) if isinstance(v, float)
              or (_is_array(v) and v["dtype"] in ("float32", "float16") and v["data"])]
    if not floats:
        return None
    path, value = _pick(rng, floats)
    if isinstance(value, float):
        return _replaced(body, path, float("nan"))
    data = bytearray(value["data"])
    dtype = np.dtype(value["dtype"])
    at = int(rng.integers(len(data) // dtype.itemsize)) * dtype.itemsize
    data[at:at + dtype.itemsize] = np.array([np.nan], dtype).tobytes()
    return _replaced(body, path, {**value, "data": bytes(data)})


def mutate(rng: np.random.Generator, payload: bytes) -> bytes:
    """One mutation of a genuine payload."""
    how = _pick(rng, ["flip", "truncate", "drop", "retype", "extreme", "nan", "reshape",
                      "rename", "same"])
    if how == "flip":
        data = bytearray(payload)
        for _ in range(int(rng.integers(1, 9))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        return bytes(data)
    if how == "truncate":
        return payload[:int(rng.integers(len(payload)))]
    if how == "same":
        return payload
    body = msgpack.unpackb(payload, raw=False)
    leaves = list(_leaves(body))
    mutated = None
    if how == "drop":
        mutated = _replaced(body, _pick(rng, leaves)[0], None, remove=True)
    elif how == "retype":
        path, value = _pick(rng, leaves)
        mutated = _replaced(body, path, _pick(rng, [t for t in OTHER_TYPES
                                                     if type(t) is not type(value)]))
    elif how == "extreme":
        ints = [p for p, v in leaves if type(v) is int]
        mutated = _replaced(body, _pick(rng, ints), _pick(rng, list(EXTREMES))) if ints else None
    elif how == "nan":
        mutated = _with_nan(rng, body)
    elif how == "rename":  # valid names of another run, role or sender
        mutated = _replaced(body, (_pick(rng, ["run", "role", "id"]),), "mallory")
    elif how == "reshape":
        arrays = [(p, v) for p, v in leaves if _is_array(v)]
        if arrays:
            path, array = _pick(rng, arrays)
            mutated = _replaced(body, path, _reshaped(rng, array))
    return msgpack.packb(mutated if mutated is not None else body, use_bin_type=True)


class Predictor:
    """The reason a receiver must refuse a payload with, or None where it may take it."""

    def __init__(self, genuine_d1: list[bytes]) -> None:
        segments = [codec.decode(p, LIMITS, D1Segment) for p in genuine_d1]
        self.steps = {(s.sender.id, s.episode, s.first_step) for s in segments}
        self.episodes = {(s.sender.id, s.episode) for s in segments}
        self.actors = {s.sender.id for s in segments}

    def __call__(self, kind: str, payload: bytes) -> str | None:
        try:
            message = codec.decode(payload, LIMITS, KIND_CLASS[kind])
        except codec.WireError as error:
            return error.reason
        if kind in ("params", "stats"):  # the actor and the learner take any run's
            return None
        if message.sender.run != RUN:
            return "wrong_run"
        if kind == "sample":
            too_big = codec.batch_nbytes(LIMITS.shapes, message.table, message.batch_size) \
                > LIMITS.max_payload - 4096
            return "too_large" if too_big else None
        if kind == "d1":
            episode = (message.sender.id, message.episode)
            if episode in self.episodes and (message.first_step == 0 or (
                    *episode, message.first_step) in self.steps):
                return "inconsistent"  # steps D1 already holds
            if message.first_step > 0 and message.sender.id not in self.actors:
                return "inconsistent"  # an episode nobody started
        return None


def prime(publisher: zenoh.Publisher, count: Callable[[], int]) -> None:
    """Put the probe until one is counted: the first put of a publisher that just matched
    can be lost (test_secure.py), which would throw the exact counts below off by one."""
    start = count()

    def counted() -> bool:
        if count() > start:
            return True
        publisher.put(PROBE)
        return False

    wait_until(counted, 20, "a probe counted", every_s=0.5)


def steady(read: Callable[[], Any]) -> Any:
    """`read()` once it gives the same twice half a second apart (late probes are in)."""
    def settled() -> tuple | None:
        first = read()
        time.sleep(0.5)
        return (first,) if read() == first else None

    return wait_until(settled, 10, "steady counts")[0]


def test_mutated_messages_are_rejected_and_counted_and_the_run_goes_on(fuzz_run, captured):
    rng = np.random.default_rng(SEED)
    predict = Predictor(captured["d1"])
    session = fuzz_run.session
    replay = lambda: counters(fuzz_run, "replay")  # noqa: E731
    rejected = lambda: collections.Counter(replay().get("rejected", {}))  # noqa: E731
    before = {"learner": counters(fuzz_run, "learner"), "actor": counters(fuzz_run, "actor")}

    keys = {"d1": KEYS.d1(ACTOR), "d2": KEYS.d2(ACTOR), "params": KEYS.params,
            "stats": KEYS.stats("actor", ACTOR)}
    publishers = {kind: declare_data_publisher(session, key) for kind, key in keys.items()}
    counted: dict[str, Callable[[], int]] = {
        "d1": lambda: rejected()["d1.not_msgpack"], "d2": lambda: rejected()["d2.not_msgpack"],
        "params": lambda: counters(fuzz_run, "actor").get("params_rejected", 0),
        "stats": lambda: counters(fuzz_run, "learner").get("stats_rejected", 0)}
    try:
        for kind, publisher in publishers.items():
            assert wait_for_subscribers(publisher, 10), kind
            prime(publisher, counted[kind])
        baseline = steady(lambda: {"replay": rejected(), "params": counted["params"](),
                                   "stats": counted["stats"]()})

        expected: collections.Counter[str] = collections.Counter()
        sent: collections.Counter[str] = collections.Counter()
        for kind in itertools.chain.from_iterable(
                itertools.repeat(k, n) for k, n in COUNTS.items()):
            payload = mutate(rng, _pick(rng, captured[kind]))
            if kind == "params" and not payload:  # a broadcast has parts only when it has bytes
                payload = PROBE
            reason = predict(kind, payload)
            if kind == "sample":
                if reason is None:
                    continue
                replies = list(session.get(KEYS.sample, payload=payload, timeout=10))
                if [r.err is not None for r in replies] == [True]:
                    expected[f"sample.{reason}"] += 1
            elif kind == "params":  # in parts, as a learner sends it: each its own broadcast
                for part in cut_into_parts(payload, LEARNER, 2**62 + sent[kind], LIMITS):
                    publishers[kind].put(part)
                if reason is not None:
                    expected[kind] += 1
            elif reason is not None:
                publishers[kind].put(payload)
                expected[f"{kind}.{reason}" if kind in ("d1", "d2") else kind] += 1
            else:
                continue
            sent[kind] += 1
        assert sent["params"] == COUNTS["params"] and expected["params"] >= 1, sent

        replay_expected = collections.Counter({k: v for k, v in expected.items() if "." in k})
        wait_until(lambda: rejected() - baseline["replay"] == replay_expected, ACCOUNTED_S,
                   f"the replay server's rejections {dict(replay_expected)}", every_s=0.5)
        wait_until(lambda: counted["stats"]() - baseline["stats"] == expected["stats"],
                   ACCOUNTED_S, f"{expected['stats']} stats rejected by the learner",
                   every_s=0.5)
        # Valid parameter mutations are taken when newer, and then refused if they do not fit.
        wait_until(lambda: counted["params"]() - baseline["params"] >= expected["params"],
                   ACCOUNTED_S, f"at least {expected['params']} parameter messages rejected",
                   every_s=0.5)
        assert steady(counted["params"]) - baseline["params"] <= sent["params"]
        # Nothing more came in: a control sent after the mutations, through each path they
        # took (a repeated genuine segment is refused by D1 itself, after the ingest queue),
        # is counted, and the counts are the predicted ones plus the controls exactly.
        repeated = captured["d1"][0]
        assert predict("d1", repeated) == "inconsistent"
        publishers["d1"].put(repeated)
        publishers["d2"].put(PROBE)
        controlled = replay_expected + collections.Counter(
            {"d1.inconsistent": 1, "d2.not_msgpack": 1})
        wait_until(lambda: rejected() - baseline["replay"] == controlled, ACCOUNTED_S,
                   f"the controls counted after the mutations, and nothing else: "
                   f"{dict(controlled)}", every_s=0.2)
        assert {name.split(".")[1] for name in replay_expected} >= {
            "truncated", "not_msgpack", "bad_type", "missing_field", "bad_shape",
            "out_of_range", "inconsistent"}
    finally:
        for publisher in publishers.values():
            publisher.undeclare()

    answer_with_mutations(fuzz_run, captured, rng)
    d1_and_d2_hold_only_what_the_actor_sent(fuzz_run)
    the_largest_version_is_taken_and_resynced_from(fuzz_run, captured, before["learner"])
    alive(fuzz_run)


def the_largest_version_is_taken_and_resynced_from(run: LiveRun, captured: dict[str, list[bytes]],
                                                   learner_before: dict) -> None:
    """A genuine broadcast with version 2**63 - 1, once the actor follows the learner again
    after the mutations (so that the resync awaited is this one's)."""
    following = run.wait_status("actor-0 following the learner after the mutations", lambda s: (
        s.get(f"actor/{ACTOR}", {}).get("param_version", 2**63)
        <= s.get("learner/0", {}).get("param_version", -1)), 60)[f"actor/{ACTOR}"]
    publisher = declare_data_publisher(run.session, KEYS.params)
    try:
        assert wait_for_subscribers(publisher, 10)
        largest = split_params(dataclasses.replace(genuine_params(captured), version=2**63 - 1),
                               LIMITS)
        for _ in range(2):  # a first put just after matching can be lost
            for part in largest:
                publisher.put(part)
    finally:
        publisher.undeclare()
    run.wait_status("the learner updating and actor-0 resynced from 2**63 - 1, following it",
                    lambda s: resynced_since(s, following) and learner_updates(s)
                    > learner_before["controller_updates"] + 5, 60)


def answer_with_mutations(run: LiveRun, captured: dict[str, list[bytes]],
                          rng: np.random.Generator) -> None:
    """Answer the learner's sample queries and everyone's status queries of the learner with
    mutated replies that do not decode, beside the genuine answers, for a few seconds."""
    garbage = {kind: [p for p in (mutate(rng, _pick(rng, captured[kind])) for _ in range(60))
                      if _does_not_decode(p)] for kind in ("sample_reply", "status")}
    assert all(len(payloads) >= 10 for payloads in garbage.values())
    cycles = {kind: itertools.cycle(payloads) for kind, payloads in garbage.items()}
    lock = threading.Lock()

    def answer(kind: str, key: str) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            with lock:
                payload = next(cycles[kind])
            query.reply(key, payload)
        return on_query

    before = learner_updates(run.status("learner"))
    status_key = KEYS.status("learner", "0")
    queryables = [run.session.declare_queryable(KEYS.sample, answer("sample_reply", KEYS.sample)),
                  run.session.declare_queryable(status_key, answer("status", status_key))]
    try:
        run.wait_status("the learner passing over mutated sample answers", lambda s: (
            s.get("learner/0", {}).get("d1_replies_rejected", 0) > 0
            and learner_updates(s) > before + 5), 60)
    finally:
        for queryable in queryables:
            queryable.undeclare()


def _does_not_decode(payload: bytes) -> bool:
    try:
        codec.decode(payload, LIMITS)
    except codec.WireError:
        return True
    return False


def d1_and_d2_hold_only_what_the_actor_sent(run: LiveRun) -> None:
    """At one instant, D1's inserted steps and D2's inserted transitions equal what actor-0
    reports it sent, and every D1 step was sent under its id."""
    def matching() -> tuple | None:
        first = counters(run, "actor")
        replay = counters(run, "replay")
        last = counters(run, "actor")
        d1, d2 = replay["d1"]["inserted"], replay["d2"]["inserted"]
        assert replay["env_steps"] == replay["actors"].get(ACTOR, 0) == d1
        assert d1 <= last["d1_steps_sent"] and d2 <= last["d2_transitions_sent"]
        sent = (first["d1_steps_sent"], first["d2_transitions_sent"])
        return sent if sent == (d1, d2) == (last["d1_steps_sent"],
                                              last["d2_transitions_sent"]) else None

    wait_until(matching, 30, "D1 and D2 holding exactly what actor-0 sent", every_s=0.2)
