"""Learner updates/s fed over Zenoh against the bare torch update, in one run.

Over Zenoh: a router and a replay server run as processes, D1 is filled by a publisher, and the
learner's own `Fetcher` (several sample queries in flight) feeds its `ControllerUpdate`, exactly
as `hdqn learner` does. Bare: the same update on batches already in memory (bench_update.py).
The two are measured alternately (bare, Zenoh, bare) since the machine is shared.

    .venv/bin/python -m bench.bench_learner [--seconds 10] [--batch 32] [--threads 1]
Target (issue 5): over Zenoh at least 0.8 of the bare update rate.
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bench.bench_replay import HDQN, stop_all
from bench.bench_update import bare_update_rate, make_learner
from hdqn.common.harness.local_processes import free_port
from hdqn.common.harness.synthetic_messages import LIMITS
from hdqn.common.model.networks import prepare_torch
from hdqn.common.runtime import process_logger
from hdqn.common.transport import codec
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.messages import D1Segment, Sender, Status
from hdqn.common.transport.session import ZenohSettings, declare_data_publisher, open_session
from hdqn.learner.fetcher import Fetcher

TARGET_RATIO = 0.8
RUN = "bench-learner"
STEPS = 100  # per segment; one episode per segment


def replay_d1_size(session, keys: Keys) -> int:
    for reply in session.get(keys.status("replay", "0"), timeout=5):
        if reply.ok is not None:
            status = codec.decode(reply.ok.payload.to_bytes(), expected=Status)
            return int(status.counters["d1"]["size"])
    return -1


def fill_d1(session, keys: Keys, transitions: int) -> None:
    """Publish random-frame episodes until the replay server holds `transitions`."""
    rng = np.random.default_rng(0)
    deadline = time.monotonic() + 30
    while replay_d1_size(session, keys) < 0:  # what is put before the server serves is lost
        if time.monotonic() > deadline:
            raise SystemExit("the replay server did not answer its status in 30 s")
        time.sleep(0.2)
    publisher = declare_data_publisher(session, keys.d1("filler"))
    sender = Sender(RUN, "actor", "filler")
    zeros = np.zeros(STEPS, np.uint8)
    for episode in range(transitions // STEPS):
        frames = rng.integers(0, 256, (STEPS + 1, 84, 84), dtype=np.uint8)
        publisher.put(codec.encode(D1Segment(
            sender=sender, episode=episode, first_step=0, frames=frames, action=zeros,
            goal=rng.integers(0, 6, STEPS, np.uint8), intrinsic=np.zeros(STEPS, np.float32),
            extrinsic=np.zeros(STEPS, np.float32), goal_reached=np.zeros(STEPS, bool),
            terminal=np.zeros(STEPS, bool), episode_end=True)))
    deadline = time.monotonic() + 60
    while replay_d1_size(session, keys) < transitions * 0.9:
        if time.monotonic() > deadline:
            raise SystemExit("the replay server did not take the transitions in 60 s")
        time.sleep(0.2)


def fed_over_zenoh(session, keys: Keys, batch: int, seconds: float, in_flight: int) -> float:
    stop = threading.Event()
    fetcher = Fetcher(session, keys, Sender(RUN, "learner", "bench"), "d1", batch,
                      in_flight, LIMITS, stop, process_logger("bench", "learner"),
                      on_progress=lambda server, progress: None)
    learner = make_learner("controller", torch.device("cpu"))
    waited = 0.0
    try:
        for _ in range(3):  # warm-up, as the bare measurement does
            learner.update(fetcher.batches.get(timeout=30))
        updates, started = 0, time.perf_counter()
        while time.perf_counter() - started < seconds:
            before = time.perf_counter()
            batch_arrays = fetcher.batches.get(timeout=30)
            waited += time.perf_counter() - before
            learner.update(batch_arrays)
            updates += 1
        rate = updates / (time.perf_counter() - started)
    finally:
        stop.set()
        for thread in fetcher.threads:
            thread.join(timeout=15)
    print(f"  (over Zenoh the network waited {waited:.2f} s of {seconds:.0f} s for batches)")
    return rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (learner default 1)")
    parser.add_argument("--in-flight", type=int, default=4)
    args = parser.parse_args()
    prepare_torch(args.threads)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(RUN)
    processes: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as workdir, contextlib.ExitStack() as stack:
        stack.callback(stop_all, processes)
        log = stack.enter_context(open(Path(workdir) / "servers.log", "wb"))
        processes.append(subprocess.Popen([HDQN, "router", "--listen", endpoint], stdout=log,
                                          stderr=subprocess.STDOUT))
        processes.append(subprocess.Popen(
            [HDQN, "replay", "--connect", endpoint, "--run", RUN,
             "--set", f"run.run_dir={workdir}", "--set", "replay.d1_capacity=20000",
             "--set", "replay.d1_min_size=1", "--set", "replay.pacing=off",
             "--set", "replay.snapshot_interval_s=0"], stdout=log, stderr=subprocess.STDOUT))
        settings = ZenohSettings(run=RUN, connect=(endpoint,), connect_timeout_s=20)
        with open_session(settings) as session:
            fill_d1(session, keys, 20_000)
            bare_before = bare_update_rate("controller", args.batch, seconds=args.seconds)
            zenoh_rate = fed_over_zenoh(session, keys, args.batch, args.seconds, args.in_flight)
            bare_after = bare_update_rate("controller", args.batch, seconds=args.seconds)
    bare = (bare_before + bare_after) / 2
    ratio = zenoh_rate / bare
    print(f"bare torch update (in memory)     {bare:7.1f} updates/s "
          f"({bare_before:.1f} before, {bare_after:.1f} after)")
    print(f"fed over Zenoh, {args.in_flight} queries in flight  {zenoh_rate:7.1f} updates/s"
          f"   ratio {ratio:.2f}   (target >= {TARGET_RATIO}: "
          f"{'PASS' if ratio >= TARGET_RATIO else 'FAIL'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
