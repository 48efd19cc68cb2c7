"""Shared helpers: free loopback ports, processes that are always ended, and messages.

The bench scripts import these too, so that a benchmark builds its messages and processes the
way the tests do.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from hdqn.common.transport.codec import WireLimits
from hdqn.common.transport.messages import (
    D1Batch,
    D1Segment,
    D2Batch,
    D2Transitions,
    Sender,
    Shapes,
)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(check: Callable[[], object], timeout_s: float, what: str,
               every_s: float = 0.02) -> object:
    """check()'s first truthy result; fails naming `what` and the last result after timeout_s."""
    deadline = time.monotonic() + timeout_s
    result = None
    while time.monotonic() < deadline:
        result = check()
        if result:
            return result
        time.sleep(every_s)
    raise AssertionError(f"not within {timeout_s:.0f} s: {what}; last: {result}")


def hdqn_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "hdqn.common.cli", *args]


class Processes:
    """Starts processes in their own session; ends every one it started, by PID."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen] = []

    def start(self, argv: list[str], log_path=None, env=None) -> subprocess.Popen:
        out = open(log_path, "ab") if log_path else subprocess.DEVNULL  # noqa: SIM115
        process = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                   stdin=subprocess.DEVNULL, start_new_session=True,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.started.append(process)
        return process

    def end_all(self) -> None:
        for process in self.started:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in self.started:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(timeout=10)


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


# --- messages of the Montezuma shapes, for codec, storage and learner tests ----------------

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


MONTEZUMA = Shapes(frame=(84, 84), stack=4, n_actions=18, n_goals=6)
LIMITS = WireLimits(MONTEZUMA)
ACTOR = Sender("default", "actor", "a0")
REPLAY = Sender("default", "replay", "0")


def segment(rng: np.random.Generator, n: int = 5, first_step: int = 0,
            shapes: Shapes = MONTEZUMA, sender: Sender = ACTOR, episode: int = 3,
            episode_end: bool = True, **changes) -> D1Segment:
    """A D1 segment of random content; `changes` replace fields."""
    fields = dict(
        sender=sender, episode=episode, first_step=first_step,
        frames=rng.integers(0, 256, (n + (first_step == 0), *shapes.frame), dtype=np.uint8),
        action=rng.integers(0, shapes.n_actions, n, dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        intrinsic=rng.standard_normal(n).astype(np.float32),
        extrinsic=rng.standard_normal(n).astype(np.float32),
        goal_reached=rng.random(n) < 0.5, terminal=np.arange(n) == n - 1,
        episode_end=episode_end)
    fields.update(changes)
    return D1Segment(**fields)


def transitions(rng: np.random.Generator, n: int = 3, shapes: Shapes = MONTEZUMA,
                sender: Sender = ACTOR, **changes) -> D2Transitions:
    """D2 transitions of random content (at least one goal choosable after each)."""
    next_goals = rng.random((n, shapes.n_goals)) < 0.7
    next_goals[:, 0] = True
    fields = dict(
        sender=sender, start_state=rng.integers(0, 256, (n, *shapes.state), dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        extrinsic_return=rng.standard_normal(n).astype(np.float32),
        end_state=rng.integers(0, 256, (n, *shapes.state), dtype=np.uint8),
        terminal=rng.random(n) < 0.5, steps=rng.integers(1, 50, n, dtype=np.int32),
        next_goals=next_goals)
    fields.update(changes)
    return D2Transitions(**fields)


def d1_batch(rng: np.random.Generator, n: int = 4, shapes: Shapes = MONTEZUMA,
             **changes) -> D1Batch:
    """A D1 batch whose states share frames as a real one does (s' is s shifted by one)."""
    frames = rng.integers(0, 256, (n + shapes.stack, *shapes.frame), dtype=np.uint8)
    window = np.arange(shapes.stack, dtype=np.int32)
    starts = rng.integers(0, n, n).astype(np.int32)
    fields = dict(
        frames=frames, state=starts[:, None] + window, next_state=starts[:, None] + window + 1,
        action=rng.integers(0, shapes.n_actions, n, dtype=np.uint8),
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        intrinsic=rng.standard_normal(n).astype(np.float32),
        extrinsic=rng.standard_normal(n).astype(np.float32),
        goal_reached=rng.random(n) < 0.3, terminal=rng.random(n) < 0.2,
        indices=np.arange(n, dtype=np.int64), weights=np.ones(n, np.float32))
    fields.update(changes)
    return D1Batch(**fields)


def d2_batch(rng: np.random.Generator, n: int = 4, shapes: Shapes = MONTEZUMA,
             **changes) -> D2Batch:
    stack = shapes.stack
    index = np.arange(n * stack, dtype=np.int32).reshape(n, stack)
    next_goals = rng.random((n, shapes.n_goals)) < 0.7
    next_goals[:, -1] = True
    fields = dict(
        frames=rng.integers(0, 256, (2 * n * stack, *shapes.frame), dtype=np.uint8),
        start_state=index, end_state=index + n * stack,
        goal=rng.integers(0, shapes.n_goals, n, dtype=np.uint8),
        extrinsic_return=rng.standard_normal(n).astype(np.float32),
        terminal=rng.random(n) < 0.3, steps=rng.integers(1, 50, n, dtype=np.int32),
        next_goals=next_goals, indices=np.arange(n, dtype=np.int64),
        weights=np.ones(n, np.float32))
    fields.update(changes)
    return D2Batch(**fields)
