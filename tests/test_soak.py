"""The soak's fault schedule: what it promises is drawn in every schedule, from its seed."""

from __future__ import annotations

import collections
import mmap
import os
import random
import subprocess
import threading
import time

import numpy as np
import zenoh

from bench.soak import memory_mib, schedule, table_mappings_mib
from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.model.params import pack_networks
from hdqn.common.runtime import TRIM_EVERY_S
from hdqn.common.transport.codec import DEFAULT_LIMITS
from hdqn.common.transport.messages import Params, Sender
from hdqn.common.transport.params_parts import PART_BYTES, ParamsAssembler, split_params
from hdqn.common.transport.session import (
    ZenohSettings,
    declare_data_publisher,
    every_reply,
    open_session,
    wait_for_subscribers,
)
from hdqn.common.transport.shared_tables import SHM_DIRECTORY
from tests.conftest import wait_until
from tests.test_replay_server import HDQN, reported_port, stop_process

PROMISED = {"router-restart", "truncated-checkpoint", "truncated-snapshot", "attach", "detach"}


def test_every_promised_fault_is_drawn_in_the_run_and_the_seed_decides_the_rest():
    for seed in range(20):
        plan = schedule(random.Random(seed), 30, 150, 60)
        kinds = [kind for _, kind, _ in plan]
        assert set(kinds) >= PROMISED, (seed, kinds)
        assert kinds.index("attach") < kinds.index("detach")
        times = [at for at, _, _ in plan]
        assert times == sorted(times) and times[0] == 60 and times[-1] <= 30 * 60 - 150
        assert set(kinds) - PROMISED <= {"kill9", "sigterm"}
        assert plan == schedule(random.Random(seed), 30, 150, 60)
    assert len({tuple(schedule(random.Random(s), 30, 150, 60)) for s in range(20)}) > 1


def test_the_memory_read_is_this_process_s_and_none_for_a_gone_pid():
    memory = memory_mib(os.getpid())
    assert 1 < memory["VmRSS"] < 64 * 1024
    assert memory["RssAnon"] + memory["RssFile"] + memory["RssShmem"] >= memory["VmRSS"] - 1
    assert memory_mib(2**22 + 1) is None


class RouterUnderBursts:
    """A real router, subscribers on "memory/params" that leave and rejoin between bursts of
    puts, and the router's private memory (RssAnon) read before, during and after."""

    def __init__(self, tmp_path, on_sample=lambda subscriber, payload: None) -> None:
        self.log = tmp_path / "router.log"
        with open(self.log, "wb") as out:
            self.router = subprocess.Popen(
                [HDQN, "router", "--listen", "tcp/127.0.0.1:0",
                 "--port-file", str(tmp_path / "router.port")],
                stdout=out, stderr=subprocess.STDOUT)
        port = reported_port(tmp_path / "router.port", self.router, 60)
        self.settings = ZenohSettings(run="memory", connect=(f"tcp/127.0.0.1:{port}",),
                                      connect_timeout_s=30)
        self.on_sample = on_sample
        self.received = 0
        self.subscribers = 0
        self.peak = 0.0
        time.sleep(TRIM_EVERY_S + 1)  # what it holds once started and trimmed
        self.before = self.anon()

    def anon(self) -> float:
        return memory_mib(self.router.pid)["RssAnon"]

    def _subscriber(self) -> zenoh.Session:
        number = self.subscribers = self.subscribers + 1

        def on_sample(sample: zenoh.Sample) -> None:
            self.received += 1
            self.on_sample(number, sample.payload.to_bytes())

        session = open_session(self.settings)
        session.declare_subscriber("memory/params", on_sample)
        return session

    def _watch(self, done: threading.Event) -> None:
        while not done.wait(0.01):
            self.peak = max(self.peak, self.anon())

    def bursts(self, puts: list[bytes], bursts: int = 4, each: int = 5) -> None:
        done = threading.Event()
        watcher = threading.Thread(target=self._watch, args=(done,))
        watcher.start()
        try:
            with open_session(self.settings) as publishing:
                publisher = declare_data_publisher(publishing, "memory/params")
                subscribers = [self._subscriber(), self._subscriber()]
                for _ in range(bursts):
                    assert wait_for_subscribers(publisher, 20)
                    for _ in range(each):
                        for payload in puts:
                            publisher.put(payload)
                    subscribers.pop(0).close()  # an actor restarts
                    subscribers.append(self._subscriber())
                for session in subscribers:
                    session.close()
                publisher.undeclare()
        finally:
            done.set()
            watcher.join()

    def stop(self) -> None:
        assert stop_process(self.router) == 0, self.log.read_text()


def test_a_routers_memory_comes_back_after_bursts_of_broadcasts_and_restarts(tmp_path):
    """Bursts of 13.5 MB messages (two Nature CNNs sent whole), subscribers leaving and
    joining between them: once quiet, the router soon holds no more private memory than
    about what it started with (glibc keeps freed buffers this size in its arenas unless
    handed back)."""
    router = RouterUnderBursts(tmp_path)
    try:
        router.bursts([os.urandom(13_500_000)])
        assert router.received >= 10, "the messages must have crossed the router"
        wait_until(lambda: router.anon() <= router.before + 8, 10 * TRIM_EVERY_S,
                   f"RssAnon back within 8 MiB of its {router.before:.0f} MiB before", every_s=0.5)
    finally:
        router.stop()


def test_a_broadcast_in_parts_never_swells_a_router_and_is_joined_whole(tmp_path):
    """The learner's broadcast of two Nature CNNs crosses in parts of 1 MiB: the router's
    private memory stays within a few MiB of where it started while bursts of them cross
    (sent whole, it rose by about 28 MiB: two broadcasts held), and every subscriber joins each
    broadcast bit for bit."""
    domain = make_domain(load_config())
    arrays = pack_networks({"controller": domain.controller_network(),
                            "meta": domain.state_network(6)})
    params = Params(Sender("memory", "learner", "0"), 9, arrays, 0.5, 1, 100, 10)
    parts = split_params(params)
    assert len(parts) >= 12 and max(map(len, parts)) <= PART_BYTES + 256
    assemblers = collections.defaultdict(lambda: ParamsAssembler(DEFAULT_LIMITS))
    joined = []

    def join(subscriber: int, payload: bytes) -> None:
        message = assemblers[subscriber].add(payload)
        if message is not None:
            joined.append(message)

    router = RouterUnderBursts(tmp_path, join)
    try:
        router.bursts(parts)
        assert router.received >= 10 * len(parts), "the broadcasts must have crossed the router"
        assert router.peak <= router.before + 8, \
            f"RssAnon {router.before:.0f} MiB before, up to {router.peak:.0f} MiB during bursts"
        # params/latest answers in the same parts, one reply each: an actor asking gets them all
        with open_session(router.settings) as learner, open_session(router.settings) as actor:
            key = "memory/params/latest"
            learner.declare_queryable(key, lambda query: [query.reply(key, p) for p in parts])

            def latest() -> list[Params]:
                asked = ParamsAssembler(DEFAULT_LIMITS)
                return [m for m in map(asked.add, every_reply(actor, key, 5)) if m is not None]

            answer = wait_until(latest, 20, "the parameters whole from params/latest")
            assert len(answer) == 1
            joined.extend(answer)
    finally:
        router.stop()
    assert len(joined) >= 10
    assert all(np.array_equal(message.arrays[name], array)
               for message in joined for name, array in arrays.items())


def test_the_table_files_a_process_maps_are_counted_apart(tmp_path):
    """A learner's mapping of the replay server's tables is the server's memory: the soak
    counts what a mapped table file holds resident apart from the process's own."""
    path = SHM_DIRECTORY / f"hdqn+soaktest+0+{os.getpid()}+{0:016x}+d1"
    try:
        with open(path, "wb") as handle:
            handle.truncate(8 * 2**20)
        with open(path, "r+b") as handle:
            mapped = mmap.mmap(handle.fileno(), 0)
        before = table_mappings_mib(os.getpid())
        mapped[:] = b"\1" * len(mapped)  # every page touched: resident
        assert table_mappings_mib(os.getpid()) - before >= 7.5
        mapped.close()
    finally:
        path.unlink(missing_ok=True)
    assert table_mappings_mib(2**22 + 1) == 0.0
