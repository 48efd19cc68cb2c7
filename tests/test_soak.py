"""The soak's fault schedule: what it promises is drawn in every schedule, from its seed."""

from __future__ import annotations

import os
import random

from bench.soak import memory_mib, schedule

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
