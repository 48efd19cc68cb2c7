"""The soak's fault schedule: what it promises is drawn in every schedule, from its seed."""

from __future__ import annotations

import mmap
import os
import random
import subprocess
import time

import zenoh

from bench.soak import memory_mib, schedule, table_mappings_mib
from hdqn.common.runtime import TRIM_EVERY_S
from hdqn.common.transport.session import (
    ZenohSettings,
    declare_data_publisher,
    open_session,
    wait_for_subscribers,
)
from hdqn.common.transport.shared_tables import SHM_DIRECTORY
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


def test_a_routers_memory_comes_back_after_bursts_of_broadcasts_and_restarts(tmp_path):
    """Bursts of 13.5 MB broadcasts (two Nature CNNs), subscribers leaving and joining between
    them: once quiet, the router holds no more private memory than about what it started with
    (glibc keeps freed buffers this size in its arenas unless handed back)."""
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        router = subprocess.Popen([HDQN, "router", "--listen", "tcp/127.0.0.1:0",
                                   "--port-file", str(tmp_path / "router.port")],
                                  stdout=out, stderr=subprocess.STDOUT)
    try:
        endpoint = f"tcp/127.0.0.1:{reported_port(tmp_path / 'router.port', router, 60)}"
        settings = ZenohSettings(run="memory", connect=(endpoint,), connect_timeout_s=30)
        received = [0]

        def subscriber() -> zenoh.Session:
            session = open_session(settings)
            session.declare_subscriber(
                "memory/params", lambda sample: received.__setitem__(0, received[0] + 1))
            return session

        time.sleep(TRIM_EVERY_S + 1)
        before = memory_mib(router.pid)["RssAnon"]
        payload = os.urandom(13_500_000)
        with open_session(settings) as publishing:
            publisher = declare_data_publisher(publishing, "memory/params")
            subscribers = [subscriber(), subscriber()]
            for _ in range(4):
                assert wait_for_subscribers(publisher, 20)
                for _ in range(5):
                    publisher.put(payload)
                subscribers.pop(0).close()  # an actor restarts
                subscribers.append(subscriber())
            for session in subscribers:
                session.close()
            publisher.undeclare()
        time.sleep(2 * TRIM_EVERY_S + 1)
        after = memory_mib(router.pid)["RssAnon"]
        assert received[0] >= 20, "the broadcasts must have crossed the router"
        assert after <= before + 8, f"RssAnon {before:.0f} MiB before, {after:.0f} MiB after"
    finally:
        assert stop_process(router) == 0, log.read_text()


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
