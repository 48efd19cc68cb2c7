"""The tests' fixtures and hooks; the helpers they share with the benches are re-exported.

Processes on loopback (`free_port`, `hdqn_command`, `Processes`, `wait_until`) and messages of
the Montezuma shapes (`segment`, `transitions`, `d1_batch`, ...) live in hdqn.common.harness,
so that bench/ and scripts/ use them without importing the tests.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from hdqn.common.harness.local_processes import (
    Processes,
    dies_with_parent,
    free_port,
    hdqn_command,
    reported_port,
    wait_until,
)
from hdqn.common.harness.synthetic_messages import (
    ACTOR,
    LIMITS,
    MONTEZUMA,
    REPLAY,
    d1_batch,
    d2_batch,
    segment,
    transitions,
)

__all__ = ["ACTOR", "LIMITS", "MONTEZUMA", "REPLAY", "Processes", "d1_batch", "d2_batch",
           "dies_with_parent", "free_port", "hdqn_command", "reported_port", "segment",
           "transitions", "wait_until"]


@pytest.fixture
def processes() -> Iterator[Processes]:
    procs = Processes()
    try:
        yield procs
    finally:
        procs.end_all()


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread, as the actor and the learner run by default (2-core machines)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """On a CI machine (CI set) every test runs: a skip, for a missing tool or anything else, is
    a failure, because .ci/run installs what the tests need first."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and os.environ.get("CI") and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.longrepr = f"skipped on a CI machine, which must run every test: {reason}"
