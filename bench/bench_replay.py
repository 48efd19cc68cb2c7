"""The replay server over Zenoh against the same work in process, measured in one run.

Starts `hdqn router`, `hdqn replay` and a bare Zenoh queryable as processes on loopback, then
runs rounds that alternate every measurement, so that load from elsewhere hits every side
alike, and prints the median of each:

- D1 inserts/s over Zenoh: a separate publishing process sends 100-step segments of 4
  interleaved actors through RELIABLE + BLOCK publishers as fast as it can; the rate is the
  transitions the server has inserted (its status) over the time since the first put.
  In process: `D1Table.add` of the same segments, no codec, no Zenoh.
- D1 batches/s of 32 and of 256 on the replay server's host: sample queries naming this host
  with several in flight, each asking for `--query-transitions` (learner.query_transitions)
  and answered with indices of that many batches (`SharedSampleReply`), whose frames are
  gathered from the server's mapped table file by the learner's own code
  (`SharedTables.gather`), beside `D1Table.sample` of the same size in process, and the
  bytes each answer moved between the processes per batch against a full reply's.
- The full-reply path (what a learner on another host gets): each reply decoded as the
  learner decodes it, over sockets, and with `--shared-memory` also from a session with
  Zenoh's shared memory. Bare Zenoh: a queryable answering a ready payload of the reply's size
  in the same way: the transport's own limit here.
- Bytes of memory per stored D1 transition over one 84x84 frame (7056 bytes).

Targets: >= 20,000 D1 transitions/s; same-host batches / in process >= 0.8 for both sizes,
and >= 600 batches/s of 256; <= 1.02 bytes ratio.

Every process runs with `zenoh.shared_memory` off, as a run does by default; `--shared-memory`
turns it on in all of them (the same-host answers then go through it too).

Run: .venv/bin/python -m bench.bench_replay [--rounds 3] [--mode client|peer] [--shared-memory]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from hdqn.common.config import LearnerConfig
from hdqn.common.harness.local_processes import free_port
from hdqn.common.harness.synthetic_messages import LIMITS
from hdqn.common.runtime import process_logger
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import (
    D1Segment,
    ReplayProgress,
    SampleReply,
    SampleRequest,
    Sender,
    SharedSampleReply,
    Status,
)
from hdqn.common.transport.session import (
    SharedMemoryPayloads,
    ZenohSettings,
    declare_data_publisher,
    open_session,
    wait_for_subscribers,
)
from hdqn.common.transport.shared_tables import SHM_DIRECTORY, host_identity
from hdqn.learner.fetcher import SharedTables, batches_per_query
from hdqn.replay_server.d1 import D1Table

FRAME = (84, 84)
SEGMENT = 100
ACTORS = 4
EPISODE = 400
SIZES = (32, 256)
RUN = "bench"
TARGET_INSERTS = 20_000.0
TARGET_RATIO = 0.8
TARGET_BATCHES_256 = 600.0
TARGET_BYTES_RATIO = 1.02
HDQN = str(Path(sys.executable).with_name("hdqn"))
SELF = [sys.executable, "-m", "bench.bench_replay"]  # this script's helper processes


class Segments:
    """D1 segments of ACTORS interleaved actors, episodes of EPISODE steps, frames from a pool."""

    def __init__(self, prefix: str, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.pool = rng.integers(0, 256, (1009, *FRAME), dtype=np.uint8)
        self.actors = [f"{prefix}a{i}" for i in range(ACTORS)]
        self.cursor = 0
        self.count = 0
        self.state = [[0, 0] for _ in range(ACTORS)]  # episode, next step

    def next(self) -> D1Segment:
        index = self.count % ACTORS
        self.count += 1
        episode, step = self.state[index]
        frames = SEGMENT + 1 if step == 0 else SEGMENT
        take = (self.cursor + np.arange(frames)) % len(self.pool)
        self.cursor = (self.cursor + frames) % len(self.pool)
        end = step + SEGMENT >= EPISODE
        self.state[index] = [episode + 1, 0] if end else [episode, step + SEGMENT]
        zeros = np.zeros(SEGMENT, np.uint8)
        actor = self.actors[index]
        return D1Segment(
            sender=Sender(RUN, "actor", actor), episode=episode, first_step=step,
            frames=self.pool[take], action=zeros, goal=zeros,
            intrinsic=np.zeros(SEGMENT, np.float32), extrinsic=np.zeros(SEGMENT, np.float32),
            goal_reached=np.zeros(SEGMENT, bool), terminal=np.zeros(SEGMENT, bool),
            episode_end=end)


# -- in process ------------------------------------------------------------------------------


def local_inserts(table: D1Table, prefix: str, transitions: int) -> float:
    segments = Segments(prefix)
    ready = [segments.next() for _ in range(transitions // SEGMENT)]
    start = time.perf_counter()
    for segment in ready:
        table.add(segment)
    return len(ready) * SEGMENT / (time.perf_counter() - start)


def local_batches(table: D1Table, size: int, seconds: float) -> float:
    rng = np.random.default_rng(0)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        table.sample(size, rng)
        count += 1
    return count / (time.perf_counter() - start)


# -- helper processes ------------------------------------------------------------------------


def publisher(endpoint: str, mode: str, prefix: str, transitions: int, shm: bool) -> int:
    """Publish `transitions` steps as 4 actors would, as fast as the server lets it; print the
    transitions per second from the first put until the server's status counts them all.

    The session stays open until then: a process that closes its session right after its last
    put loses what is still in flight (seen here: about 16 MiB, the shared-memory pool).
    """
    keys = Keys(RUN)
    segments = Segments(prefix, seed=1)
    with open_session(ZenohSettings(run=RUN, connect=(endpoint,), mode=mode,
                                    shared_memory=shm)) as session:
        publishers = {actor: declare_data_publisher(session, keys.d1(actor))
                      for actor in segments.actors}
        for pub in publishers.values():
            if not wait_for_subscribers(pub, 20):
                raise SystemExit("no replay server subscribed")
        before = status(session)["d1"]["inserted"]
        start = time.perf_counter()
        sent = 0
        while sent < transitions:
            segment = segments.next()
            publishers[segment.sender.id].put(codec.encode(segment))
            sent += segment.n_steps
        put_s = time.perf_counter() - start
        wait_for(lambda: status(session)["d1"]["inserted"] >= before + sent, 120,
                 "every transition to be inserted", lambda: status(session))
        rate = sent / (time.perf_counter() - start)
        for pub in publishers.values():
            pub.undeclare()
    print(json.dumps({"rate": rate, "put_s": put_s, "sent": sent}), flush=True)
    return 0


def bare_key(size: int) -> str:
    return f"{Keys(RUN).prefix}/bare/{size}"


def bare_queryable(endpoint: str, mode: str, sizes: list[int], shm: bool) -> int:
    """Answer every query on bare/<size> with a ready payload of that many bytes, put in shared
    memory as the replay server puts its replies (where `shm`), until SIGTERM."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    log = process_logger("bench", "bare")
    with open_session(ZenohSettings(run=RUN, connect=(endpoint,), mode=mode,
                                    shared_memory=shm)) as session:
        shared = SharedMemoryPayloads(256 if shm else 0, log)
        declared = []
        for nbytes in sizes:
            key = bare_key(nbytes)

            def reply(query: zenoh.Query, payload: bytes = os.urandom(nbytes),
                      key: str = key) -> None:
                with query:
                    query.reply(key, shared.wrap(payload))

            declared.append(session.declare_queryable(key, reply))
        print("ready", flush=True)
        while not stop.is_set():
            stop.wait(0.5)
        for queryable in declared:
            queryable.undeclare()
    return 0


def stop_all(processes: list[subprocess.Popen]) -> None:
    """SIGTERM the processes this run started, newest first; kill one that hangs."""
    for process in reversed(processes):
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            process.wait(60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(10)


# -- over Zenoh ------------------------------------------------------------------------------


def status(session: zenoh.Session) -> dict | None:
    for reply in session.get(Keys(RUN).status("replay", "0"), timeout=5):
        if reply.ok is not None:
            return codec.decode(reply.ok.payload.to_bytes(), expected=Status).counters
    return None


def wait_for(condition: Callable[[], object], timeout: float, what: str,
             explain: Callable[[], object] = lambda: "") -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise SystemExit(f"timed out waiting for {what} {explain()}")


def zenoh_inserts(endpoint: str, mode: str, prefix: str, transitions: int, shm: bool) -> dict:
    published = subprocess.run(
        [*SELF, "--role", "publisher", "--endpoint", endpoint, "--mode", mode,
         "--prefix", prefix, "--transitions", str(transitions),
         *(["--shared-memory"] if shm else [])],
        capture_output=True, text=True, timeout=600)
    if published.returncode:
        raise SystemExit(f"publisher failed: {published.stderr[-2000:]}")
    return json.loads(published.stdout.strip().splitlines()[-1])


def query_rate(session: zenoh.Session, selector: str, payloads: list[bytes] | None,
               seconds: float, in_flight: int, shared: SharedTables | None = None,
               moved: list[int] | None = None) -> float:
    """Replies (batches) per second with `in_flight` queries outstanding (one thread each);
    sample replies are decoded and checked as the learner's fetcher does, and with `shared`
    their batches' frames gathered from the server's table files as it does (a raced batch is
    not counted); `moved` gets each reply's size per batch."""
    counts = [0] * in_flight
    deadline = time.perf_counter() + seconds
    kind = SharedSampleReply if shared is not None else SampleReply

    def loop(slot: int) -> None:
        request = slot
        while time.perf_counter() < deadline:
            payload = payloads[request % len(payloads)] if payloads else None
            for reply in session.get(selector, payload=payload, timeout=10):
                data = reply.ok.payload.to_bytes()
                if payloads:
                    answer = codec.decode(data, LIMITS, kind)
                    assert answer.request_id == request % len(payloads)
                if shared is not None:
                    got = sum(batch is not None for batch in shared.gather(answer))
                else:
                    got = 1
                if moved is not None and slot == 0:
                    moved.append(len(data) / got if got else len(data))
                counts[slot] += got
            request += in_flight

    threads = [threading.Thread(target=loop, args=(slot,)) for slot in range(in_flight)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return sum(counts) / (time.perf_counter() - start)


def reply_bytes(table: D1Table, size: int) -> int:
    """The size of an encoded reply of `size` transitions of this table."""
    batch = table.sample(size, np.random.default_rng(1))
    reply = SampleReply(Sender(RUN, "replay", "0"), 0, ReplayProgress(0, 0), batch)
    return len(codec.encode(reply))


def measure(args: argparse.Namespace, workdir: Path) -> dict[str, list[float]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    results: dict[str, list[float]] = {}

    def record(name: str, value: float) -> None:
        results.setdefault(name, []).append(value)

    table = D1Table(args.capacity)
    local_inserts(table, "fill", args.capacity + SEGMENT * ACTORS)  # as full as the server's
    nbytes = {size: reply_bytes(table, size) for size in SIZES}
    processes: list[subprocess.Popen] = []
    shm = args.shared_memory
    zenoh_sets = ["--set", f"zenoh.shared_memory={str(shm).lower()}"]
    with contextlib.ExitStack() as stack:
        logs = {name: stack.enter_context(open(workdir / f"{name}.log", "wb"))
                for name in ("router", "replay", "bare")}
        stack.callback(stop_all, processes)
        processes.append(subprocess.Popen([HDQN, "router", "--listen", endpoint, *zenoh_sets],
                                          stdout=logs["router"], stderr=subprocess.STDOUT))
        processes.append(subprocess.Popen(
            [HDQN, "replay", "--connect", endpoint, "--run", RUN, "--mode", args.mode,
             "--set", f"run.run_dir={workdir}", "--set", f"replay.d1_capacity={args.capacity}",
             "--set", "replay.d1_min_size=1", "--set", "replay.pacing=off",
             "--set", "replay.d2_capacity=16", "--set", "replay.d2_min_size=1",
             "--set", "replay.shared_tables=shm", "--set", "replay.snapshot_interval_s=0",
             *zenoh_sets],
            stdout=logs["replay"], stderr=subprocess.STDOUT))
        bare = subprocess.Popen(
            [*SELF, "--role", "bare", "--endpoint", endpoint, "--mode", args.mode, "--bytes",
             *[str(nbytes[size]) for size in SIZES], *(["--shared-memory"] if shm else [])],
            stdout=subprocess.PIPE, stderr=logs["bare"], text=True)
        processes.append(bare)
        sessions = {way: stack.enter_context(open_session(ZenohSettings(
            run=RUN, connect=(endpoint,), mode=args.mode, connect_timeout_s=20,
            shared_memory=way == "shm")))  # the same-host path goes through the first
            for way in (("shm", "socket") if shm else ("socket",))}
        session = next(iter(sessions.values()))
        wait_for(lambda: status(session), 30, "the replay server")
        bare.stdout.readline()
        zenoh_inserts(endpoint, args.mode, "fill", args.capacity + SEGMENT * ACTORS, shm)
        learner = Sender(RUN, "learner", "bench")
        requests = {size: [codec.encode(SampleRequest(learner, "d1", size, i))
                           for i in range(1024)] for size in SIZES}
        host = host_identity()
        same_host = {size: [codec.encode(SampleRequest(
            learner, "d1", size, i, host, batches_per_query(size, args.query_transitions,
                                                            LIMITS.max_batches)))
            for i in range(1024)] for size in SIZES}
        shared = SharedTables(SHM_DIRECTORY, RUN, LIMITS.shapes)
        moved: dict[int, list[int]] = {size: [] for size in SIZES}
        for round_index in range(args.rounds):
            prefix = f"r{round_index}"
            record("local_inserts", local_inserts(table, prefix, args.transitions))
            report = zenoh_inserts(endpoint, args.mode, prefix, args.transitions, shm)
            record("zenoh_inserts", report["rate"])
            record("put_s", report["put_s"])
            for size in SIZES:
                record(f"local_{size}", local_batches(table, size, args.seconds))
                record(f"mapped_{size}", query_rate(session, Keys(RUN).sample, same_host[size],
                                                    args.seconds, args.in_flight, shared,
                                                    moved[size]))
                for way, through in sessions.items():
                    record(f"zenoh_{size}_{way}", query_rate(
                        through, Keys(RUN).sample, requests[size], args.seconds,
                        args.in_flight))
                    record(f"bare_{size}_{way}", query_rate(
                        through, bare_key(nbytes[size]), None, args.seconds, args.in_flight))
        served = status(session)
    results["server_bytes_ratio"] = [served["d1"]["nbytes"] / served["d1"]["capacity"]
                                     / (FRAME[0] * FRAME[1])]
    results["local_bytes_ratio"] = [table.nbytes / table.capacity / (FRAME[0] * FRAME[1])]
    results["rejected"] = [served["rejected_total"]]
    results["waits"] = [served["ingest"]["waits"]]
    results["shm_replies"] = [served["replies"]["shared_memory"]]
    results["byte_replies"] = [served["replies"]["bytes"]]
    results["gathered"] = [served["d1"]["shared_answers"]]
    results["remaps"] = [shared.remaps]
    for size in SIZES:
        results[f"mib_{size}"] = [nbytes[size] / 2**20]
        results[f"moved_{size}"] = [statistics.median(moved[size])]
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--capacity", type=int, default=50_000, help="D1 ring slots")
    parser.add_argument("--transitions", type=int, default=60_000,
                        help="D1 steps inserted per round, each way")
    parser.add_argument("--seconds", type=float, default=2.0, help="per sampling measurement")
    parser.add_argument("--in-flight", type=int, default=4, help="sample queries outstanding")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--query-transitions", type=int,
                        default=LearnerConfig.query_transitions,
                        help="transitions a same-host query asks for (learner.query_transitions)")
    parser.add_argument("--mode", choices=("client", "peer"), default="client")
    parser.add_argument("--shared-memory", action="store_true",
                        help="every process with zenoh.shared_memory on (off by default, as in "
                             "a run): full replies also through Zenoh's shared memory")
    parser.add_argument("--role", choices=("main", "publisher", "bare"), default="main",
                        help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--prefix", default="", help=argparse.SUPPRESS)
    parser.add_argument("--bytes", type=int, nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "publisher":
        return publisher(args.endpoint, args.mode, args.prefix, args.transitions,
                         args.shared_memory)
    if args.role == "bare":
        return bare_queryable(args.endpoint, args.mode, args.bytes, args.shared_memory)
    if args.capacity < 10 * SEGMENT or args.transitions < SEGMENT or args.in_flight < 1 \
            or args.rounds < 1 or args.seconds <= 0:
        parser.error(f"--capacity >= {10 * SEGMENT}, --transitions >= {SEGMENT}, and "
                     "--in-flight, --rounds, --seconds positive")

    with tempfile.TemporaryDirectory(prefix="bench_replay.") as workdir:
        results = measure(args, Path(workdir))
    m = {name: statistics.median(values) for name, values in results.items()}
    n = args.in_flight
    print(f"D1 replay over Zenoh ({args.mode} mode, through hdqn router, shared memory "
          f"{'on' if args.shared_memory else 'off'}) vs in process: "
          f"capacity {args.capacity}, {args.transitions} transitions a round in segments of "
          f"{SEGMENT}, median of {args.rounds} rounds, {n} queries in flight (same host: "
          f"{args.query_transitions} transitions each), {os.cpu_count()} CPUs")
    ratio = m["zenoh_inserts"] / m["local_inserts"]
    print(f"  D1 inserts/s (transitions)   zenoh {m['zenoh_inserts']:9.0f}   in-process "
          f"{m['local_inserts']:9.0f}   zenoh/in-process {ratio:.3f}   (puts done in "
          f"{m['put_s']:.2f} s, ingest queue waits {m['waits']:.0f}, rejected "
          f"{m['rejected']:.0f})")
    for size in SIZES:
        local, mapped = m[f"local_{size}"], m[f"mapped_{size}"]
        print(f"  batches/s of {size:>3}, same host (indices; frames gathered from the mapped "
              f"table)  {mapped:7.0f}   in process {local:7.0f}   same host/in-process "
              f"{mapped / local:.2f}   bytes moved per batch: {m[f'moved_{size}'] / 1024:.1f} KiB"
              f" (full reply {m[f'mib_{size}'] * 1024:.0f} KiB)")
        for way in ("shm", "socket") if args.shared_memory else ("socket",):
            zenoh_rate, bare_rate = m[f"zenoh_{size}_{way}"], m[f"bare_{size}_{way}"]
            print(f"  batches/s of {size:>3} ({m[f'mib_{size}']:.1f} MiB), "
                  f"{'shared memory' if way == 'shm' else 'socket       '}  zenoh "
                  f"{zenoh_rate:7.0f}   bare zenoh {bare_rate:7.0f}   in process {local:7.0f}"
                  f"   zenoh/in-process {zenoh_rate / local:.2f}   zenoh/bare "
                  f"{zenoh_rate / bare_rate:.2f}")
    print(f"  replies the server put in shared memory: {m['shm_replies']:.0f}, as bytes "
          f"{m['byte_replies']:.0f}; answered with indices: {m['gathered']:.0f} (table files "
          f"mapped: {m['remaps']:.0f})")
    print(f"  bytes per stored D1 transition / 7056: {m['server_bytes_ratio']:.4f} (server), "
          f"{m['local_bytes_ratio']:.4f} (in process)")
    verdicts = [
        (f"D1 inserts over Zenoh >= {TARGET_INSERTS:,.0f}/s", m["zenoh_inserts"] >= TARGET_INSERTS),
        *[(f"batches of {size}, same host / in process >= {TARGET_RATIO}",
           m[f"mapped_{size}"] / m[f"local_{size}"] >= TARGET_RATIO) for size in SIZES],
        (f"batches of 256, same host >= {TARGET_BATCHES_256:.0f}/s",
         m["mapped_256"] >= TARGET_BATCHES_256),
        (f"bytes per D1 transition / 7056 <= {TARGET_BYTES_RATIO}",
         m["server_bytes_ratio"] <= TARGET_BYTES_RATIO),
    ]
    for name, ok in verdicts:
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
