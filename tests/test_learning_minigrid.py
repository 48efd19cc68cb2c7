"""h-DQN learns: through the real processes `hdqn train` starts, DoorKey-5x5 is solved.

The guard of the whole learning path (actor's loop, segments and masks on the wire, D1/D2,
sampling, the TD targets, the targets' refresh, broadcasts back to the actor): if any part of
it breaks, the greedy success falls below the bar or the controller's values stop being the
values of reaching its goals. Greedy success alone would miss two breaks: in DoorKey the state
tells which subgoal comes next, so a controller blind to its goal mask still solves the task,
and Q1 without the done mask still ranks actions well enough while its values run away.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hdqn.actors.evaluate import Agent, load_agent, play
from tests.conftest import hdqn_command

pytestmark = pytest.mark.slow

ENV_ID = "MiniGrid-DoorKey-5x5-v0"
# Env steps of training. At the cadence (16 samples per env step) three runs of seed 0 reached
# a mean training return of 0.95 by 17,900-19,400 steps.
STEPS = 25_000
TIME_CAP_S = 400  # about 60 s alone on 2 cores; a run this slow is broken
EPISODES = 100
BAR = 0.8


def greedy_success(agent: Agent) -> float:
    summaries = play(agent, EPISODES, epsilon=0.0, seed=12_345)
    return float(np.mean([s.events.get("goal", 0) > 0 for s in summaries]))


def start_values(agent: Agent, layouts: int = 100) -> np.ndarray:
    """max_a Q1(s0, a; g) for each goal (columns: key, door, goal) at new layouts' starts."""
    domain, controller = agent.domain, agent.networks["controller"]
    goals = torch.arange(domain.n_goals)
    values = []
    for seed in range(layouts):
        env = domain.make_env(seed=20_000 + seed)
        frame, _info = env.reset()
        env.close()
        state = torch.from_numpy(np.asarray(frame))  # (stack, planes, H, W)
        states = state.expand(domain.n_goals, *state.shape)
        with torch.no_grad():
            values.append(controller(states, domain.goal_masks(states, goals)).amax(1).numpy())
    return np.array(values)


@pytest.mark.timeout(TIME_CAP_S + 180)  # the cap is reported as such, not as a pytest timeout
def test_hdqn_solves_doorkey_5x5_through_the_real_processes(tmp_path, processes):
    run_dir = tmp_path / "run"
    launcher = processes.start(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run", "learns", "--run-dir",
        str(run_dir), "--port", "0", "--steps", str(STEPS), "--duration",
        str(TIME_CAP_S), "--set", f"minigrid.env_id={ENV_ID}"), log_path=tmp_path / "train.log")
    assert launcher.wait(timeout=TIME_CAP_S + 60) == 0, (
        (tmp_path / "train.log").read_text()[-3000:])
    # Trained to a step count, never to a clock: the cap is a failure, not a shorter training.
    result = json.loads((run_dir / "train-result.json").read_text())
    assert result["stopped_by"] == "steps", (
        f"the time cap of {TIME_CAP_S} s stopped training at {result['env_steps']:,} of "
        f"{STEPS:,} env steps")
    agent = load_agent(run_dir)
    assert agent.domain.goal_names == ("key", "door", "goal")
    success = greedy_success(agent)
    assert success >= BAR, f"greedy success {success:.2f} over {EPISODES} episodes"
    values = start_values(agent)
    # Reaching pays 1 and ends the option: no value of a goal can be more.
    assert values.max() <= 1.1, f"Q1 runs beyond what an option earns: {values.max():.2f}"
    # Each subgoal is reached through the ones before it, so gamma ranks them by distance.
    ranked = np.mean((values[:, 0] > values[:, 1]) & (values[:, 1] > values[:, 2]))
    assert ranked >= 0.9, (f"Q1 tells the goals apart at only {ranked:.0%} of the starts; "
                           f"mean values {values.mean(0).round(3)}")
