"""h-DQN learns: through the real processes `hdqn train` starts, DoorKey-5x5 is solved.

The guard of the whole learning path (actor's loop, segments and masks on the wire, D1/D2,
sampling, the TD targets, the targets' refresh, broadcasts back to the actor): if any part of
it breaks, the greedy success falls below the bar.
"""

from __future__ import annotations

import numpy as np
import pytest

from hdqn.actors.evaluate import load_agent, play
from tests.conftest import free_port, hdqn_command

pytestmark = pytest.mark.slow

ENV_ID = "MiniGrid-DoorKey-5x5-v0"
STEPS = 40_000  # env steps of training: solved by about 30,000 on every seed tried
EPISODES = 100
BAR = 0.8


def greedy_success(run_dir) -> float:
    agent = load_agent(run_dir)
    summaries = play(agent, EPISODES, epsilon=0.0, seed=12_345)
    return float(np.mean([s.events.get("goal", 0) > 0 for s in summaries]))


def test_hdqn_solves_doorkey_5x5_through_the_real_processes(tmp_path, processes):
    run_dir = tmp_path / "run"
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run", "learns", "--run-dir",
        str(run_dir), "--port", str(free_port()), "--steps", str(STEPS), "--duration", "120",
        "--set", f"minigrid.env_id={ENV_ID}"), log_path=tmp_path / "train.log")
    assert launcher.wait(timeout=180) == 0, (tmp_path / "train.log").read_text()[-3000:]
    success = greedy_success(run_dir)
    assert success >= BAR, f"greedy success {success:.2f} over {EPISODES} episodes"
