"""The launcher's supervision of its children (`hdqn train`), with real child processes: a dead
learner or replay server stops the run with exit 1, losing every actor stops it, and a child
that outlives its grace period is killed. Each case is shown through the exit code and
train-result.json, not the log's wording."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import pytest

from hdqn.common.commands import train
from hdqn.common.commands.train import Child, Launcher
from hdqn.common.config import load_config
from tests.conftest import wait_until

# A child that stops cleanly on SIGTERM, as every hdqn process does.
SLEEPER = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *_: sys.exit(0)); "
           "time.sleep(60)")
STUBBORN = ("import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('ignoring SIGTERM', flush=True); time.sleep(60)")


def launcher(tmp_path, roles: dict[str, str]) -> Launcher:
    """A launcher whose children are the given Python one-liners, one per 'role/id'."""
    config = load_config(None, [f"run.run_dir={tmp_path}"], "test")
    supervisor = Launcher(argparse.Namespace(), config)
    for name, code in roles.items():
        role, ident = name.split("/")
        log_path = tmp_path / f"{role}-{ident}.log"
        process = subprocess.Popen([sys.executable, "-c", code], stdout=log_path.open("wb"),
                                   stderr=subprocess.STDOUT)
        supervisor.children.append(Child(role, ident, process, log_path))
    return supervisor


def settle(supervisor: Launcher, timeout_s: float = 20.0) -> None:
    """Check the children until the launcher decides to stop."""
    deadline = time.monotonic() + timeout_s
    while not supervisor.stop.is_set():
        assert time.monotonic() < deadline, "the launcher never decided to stop"
        supervisor.check_children()
        time.sleep(0.05)


@pytest.mark.parametrize("dead", ["learner/0", "replay/0"])
def test_a_dead_learner_or_replay_server_stops_the_run_with_exit_1(tmp_path, dead):
    roles = {"replay/0": SLEEPER, "learner/0": SLEEPER, "actor/actor-0": SLEEPER}
    roles[dead] = "raise SystemExit(4)"
    supervisor = launcher(tmp_path, roles)
    settle(supervisor)
    assert supervisor.stop_cause == "child"
    code = supervisor.shutdown()
    supervisor.write_result(0, 1.0, code)
    assert code == 1
    assert json.loads((tmp_path / "train-result.json").read_text())["stopped_by"] == "child"
    assert all(child.process.poll() is not None for child in supervisor.children)


def test_losing_every_actor_stops_the_run_but_one_actor_is_not_enough(tmp_path):
    supervisor = launcher(tmp_path, {"learner/0": SLEEPER, "actor/a": "raise SystemExit(1)",
                                     "actor/b": SLEEPER})
    supervisor.children[1].process.wait(timeout=20)
    supervisor.check_children()
    assert not supervisor.stop.is_set()  # actor b still acts
    supervisor.children[2].process.kill()
    settle(supervisor)
    assert supervisor.stop_cause == "actors"
    assert supervisor.shutdown() == 0  # actors dying is not the run failing


def test_a_child_that_outlives_its_grace_period_is_killed(tmp_path, monkeypatch):
    monkeypatch.setitem(train.GRACE_S, "learner", 1.0)
    supervisor = launcher(tmp_path, {"learner/0": STUBBORN, "actor/a": SLEEPER})
    wait_until(lambda: "ignoring SIGTERM" in supervisor.children[0].log_path.read_text(), 20,
               "the child to ignore SIGTERM")
    started = time.monotonic()
    code = supervisor.shutdown()
    assert time.monotonic() - started < 10.0
    learner = supervisor.children[0].process
    assert learner.returncode == -9  # SIGTERM ignored, then SIGKILL
    assert code == 1
