"""Tabular h-DQN and Q-learning: updates happen, runs repeat, and h-DQN beats the baseline."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hdqn.common.algo.loop import ControllerTransition, MetaTransition
from hdqn.common.config import MdpConfig
from hdqn.common.mdp import env as sdp
from hdqn.common.mdp.tabular import (
    TabularHDQN,
    greedy_flat_value,
    greedy_hierarchical_value,
    run_hdqn,
    run_q_learning,
)


def test_controller_and_meta_updates_move_the_tables_by_the_td_error():
    agent = TabularHDQN(learning_rate=0.5, gamma=0.9, episodes=1)
    agent.q1[3, 5] = [0.2, 0.4]
    agent.controller_transition(ControllerTransition(
        env_index=0, episode=0, step=0, state=2, goal=5, action=1, intrinsic=0.0, extrinsic=0.0,
        next_state=3, goal_reached=False, terminal=False, truncated=False))
    assert agent.q1[2, 5, 1] == pytest.approx(0.5 * 0.9 * 0.4)
    agent.controller_transition(ControllerTransition(
        env_index=0, episode=0, step=1, state=4, goal=5, action=1, intrinsic=1.0, extrinsic=0.0,
        next_state=5, goal_reached=True, terminal=False, truncated=False))
    assert agent.q1[4, 5, 1] == pytest.approx(0.5)  # done: no bootstrap
    agent.q2[5] = [1.0, 0, 0, 0, 0, 0]
    agent.meta_transition(MetaTransition(env_index=0, episode=0, start_state=1, goal=5,
                                         extrinsic_return=0.0, end_state=5, terminal=False,
                                         steps=4, next_goals=np.ones(6, bool)))
    assert agent.q2[1, 5] == pytest.approx(0.5 * 0.9 * 1.0)
    assert (agent.controller_updates, agent.meta_updates) == (2, 1)


def test_training_updates_both_tables():
    cfg = MdpConfig(episodes=300, anneal_steps=1000)
    result, agent = run_hdqn(cfg, seed=3)
    assert agent.controller_updates == result.steps > 300
    assert 300 <= agent.meta_updates <= agent.controller_updates
    assert np.count_nonzero(agent.q1) > 10 and np.count_nonzero(agent.q2) > 5


def test_same_seed_same_numbers_other_seed_other_numbers():
    cfg = MdpConfig(episodes=500, anneal_steps=2000)
    a, _ = run_hdqn(cfg, seed=11)
    b, _ = run_hdqn(cfg, seed=11)
    c, _ = run_hdqn(cfg, seed=12)
    assert np.array_equal(a.episode_rewards, b.episode_rewards)
    assert np.array_equal(a.visits, b.visits)
    assert not np.array_equal(a.visits, c.visits)
    f1, _ = run_q_learning(cfg, seed=11)
    f2, _ = run_q_learning(cfg, seed=11)
    assert np.array_equal(f1.episode_rewards, f2.episode_rewards)


def test_greedy_evaluation_matches_known_policies():
    q1 = np.zeros((6, 6, 2))
    q1[:, :, sdp.RIGHT] = 1.0  # go right for every goal ...
    q1[:, 0, :] = [1.0, 0.0]  # ... except towards s1
    q2 = np.zeros((6, 6))
    q2[:, 5] = 1.0  # aim for s6 ...
    q2[5, :] = [1.0, 0, 0, 0, 0, 0]  # ... and from s6 aim for s1
    assert greedy_hierarchical_value(q1, q2) == pytest.approx(0.208)
    always_left = np.zeros((6, 2))
    always_left[:, sdp.LEFT] = 1.0
    assert greedy_flat_value(always_left) == pytest.approx(0.01)


def test_greedy_evaluation_agrees_with_monte_carlo_on_a_learned_policy():
    cfg = MdpConfig(episodes=3000, anneal_steps=5000)
    result, agent = run_hdqn(cfg, seed=0)
    env = sdp.StochasticDecisionProcess()
    env.reset(seed=0)
    total, episodes = 0.0, 20_000
    for _ in range(episodes):
        state, _ = env.reset()
        goal = int(np.argmax(agent.q2[state]))
        for _ in range(sdp.MAX_EPISODE_STEPS):
            state, reward, terminated, _, _ = env.step(int(np.argmax(agent.q1[state, goal])))
            total += reward
            if terminated:
                break
            if state == goal:
                goal = int(np.argmax(agent.q2[state]))
    assert total / episodes == pytest.approx(result.greedy_reward, abs=0.012)


@pytest.mark.slow
def test_hdqn_learns_where_q_learning_does_not():
    cfg = MdpConfig()
    hdqn, _ = run_hdqn(cfg, seed=0)
    flat, _ = run_q_learning(cfg, seed=0)
    assert hdqn.episode_rewards[-1000:].mean() > 0.1
    assert hdqn.greedy_reward == pytest.approx(0.208, abs=1e-6)
    assert flat.episode_rewards[-1000:].mean() < 0.04


def test_mdp_command_writes_table_plots_and_json(tmp_path):
    args = [sys.executable, "-m", "hdqn.common.cli", "mdp", "--out", str(tmp_path),
            "--set", "mdp.seeds=2", "--set", "mdp.episodes=2000", "--set",
            "mdp.anneal_steps=4000", "--set", "mdp.workers=1"]
    first = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert first.returncode == 0, first.stderr
    assert "h-DQN" in first.stdout and "Q-learning" in first.stdout and "0.2080" in first.stdout
    for name in ("results.json", "reward.png", "visits.png"):
        assert (tmp_path / name).stat().st_size > 1000
    summary = json.loads((tmp_path / "results.json").read_text())
    assert summary["optimum"] == pytest.approx(0.208)
    assert len(summary["methods"]["h-DQN"]["final_reward_per_seed"]) == 2
    assert len(summary["methods"]["h-DQN"]["visits_curve"]["s6"]) == 2
    second = subprocess.run(args, capture_output=True, text=True, timeout=120)
    again = json.loads((tmp_path / "results.json").read_text())
    assert second.returncode == 0
    assert again["methods"] == summary["methods"] and again["seeds"] == [0, 1]
    seeded = subprocess.run([*args, "--set", "run.seed=5"], capture_output=True, text=True,
                            timeout=120)
    other = json.loads((tmp_path / "results.json").read_text())
    assert seeded.returncode == 0 and "seeds 5..6" in seeded.stdout
    assert other["seeds"] == [5, 6]
    assert other["methods"]["h-DQN"]["final_reward_per_seed"] \
        != summary["methods"]["h-DQN"]["final_reward_per_seed"]
