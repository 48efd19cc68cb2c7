"""The six-state process: the paper's dynamics and reward rule, and the exact optimum."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from hdqn.common.mdp import env as sdp


def test_passes_gymnasium_env_checker():
    check_env(sdp.StochasticDecisionProcess(), skip_render_check=True)


def test_registered_id_makes_the_env():
    env = gym.make("hdqn.common.mdp.env:" + sdp.ENV_ID)
    state, _ = env.reset(seed=0)
    assert state == sdp.START


def test_right_succeeds_about_half_the_time():
    env = sdp.StochasticDecisionProcess()
    env.reset(seed=123)
    moves = []
    for _ in range(4000):
        env.state, env.visited_far_end = 2, False  # s3: both neighbours are non-terminal
        nxt, *_ = env.step(sdp.RIGHT)
        moves.append(nxt - 2)
    moves = np.array(moves)
    assert set(moves) == {-1, 1}
    assert abs((moves == 1).mean() - 0.5) < 0.03  # 4000 draws: sd 0.008


def test_left_always_moves_left_and_s1_is_terminal():
    env = sdp.StochasticDecisionProcess()
    env.reset(seed=1)
    state, reward, terminated, truncated, info = env.step(sdp.LEFT)
    assert (state, terminated, truncated) == (0, True, False)
    assert reward == pytest.approx(0.01)
    assert info["visited_s6"] is False


def test_reward_is_one_only_after_visiting_s6():
    env = sdp.StochasticDecisionProcess()
    env.reset(seed=7)
    for _ in range(10_000):
        if env.state == sdp.FAR_END:
            break
        env.step(sdp.RIGHT)
        if env.state == sdp.TERMINAL:
            env.reset()
    assert env.state == sdp.FAR_END and env.visited_far_end
    total, terminated = 0.0, False
    while not terminated:
        _, reward, terminated, _, _ = env.step(sdp.LEFT)
        total += reward
    assert total == 1.0


def test_value_iteration_finds_the_known_optimum():
    value, policy = sdp.optimal_value()
    assert value == pytest.approx(0.2 + 0.8 * 0.01, abs=1e-9)
    # Right until s6, then left.
    assert all(policy[s, 0] == sdp.RIGHT for s in range(1, 5))
    assert all(policy[s, 1] == sdp.LEFT for s in range(1, 6))
