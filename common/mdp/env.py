"""The paper's first experiment: a six-state stochastic decision process (its Figure 2).

States s1..s6 are observed as 0..5; the agent starts in s2. `left` moves left surely; `right`
moves right with probability 0.5 and left otherwise; s1 is terminal and pays 1 if s6 was
visited on the way, else 0.01 (the paper's value). The reward depends on history, which the
observation does not show: that is what makes flat Q-learning settle for 0.01.

    gymnasium.make("hdqn.common.mdp.env:hdqn/StochasticDecisionProcess-v0")
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ENV_ID = "hdqn/StochasticDecisionProcess-v0"
N_STATES = 6
START, TERMINAL, FAR_END = 1, 0, 5
LEFT, RIGHT = 0, 1
RIGHT_SUCCESS = 0.5
REWARD_AFTER_FAR_END, REWARD_OTHERWISE = 1.0, 0.01
MAX_EPISODE_STEPS = 1000  # far beyond any sensible episode; bounds a policy that loops


class StochasticDecisionProcess(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["ansi"]}

    def __init__(self, render_mode: str | None = None) -> None:
        self.observation_space = spaces.Discrete(N_STATES)
        self.action_space = spaces.Discrete(2)
        self.render_mode = render_mode
        self.state = START
        self.visited_far_end = False

    def _info(self) -> dict[str, Any]:
        return {"state": self.state, "visited_s6": self.visited_far_end}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state, self.visited_far_end = START, False
        return self.state, self._info()

    def step(self, action: int):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be 0 (left) or 1 (right), got {action!r}")
        if action == RIGHT and self.np_random.random() < RIGHT_SUCCESS:
            self.state = min(self.state + 1, FAR_END)
        else:
            self.state = self.state - 1
        self.visited_far_end |= self.state == FAR_END
        terminated = self.state == TERMINAL
        reward = 0.0
        if terminated:
            reward = REWARD_AFTER_FAR_END if self.visited_far_end else REWARD_OTHERWISE
        return self.state, reward, terminated, False, self._info()

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        cells = [f"[s{i + 1}]" if i == self.state else f" s{i + 1} " for i in range(N_STATES)]
        return " ".join(cells) + ("  (s6 visited)" if self.visited_far_end else "")


def optimal_value() -> tuple[float, np.ndarray]:
    """Value iteration on the Markov process (state, visited-s6); returns V(start) and policy.

    Undiscounted, since the task is episodic and every proper policy ends with probability 1.
    """
    values = np.zeros((N_STATES, 2))
    policy = np.zeros((N_STATES, 2), dtype=np.int64)
    for _ in range(100_000):
        new = values.copy()
        for state in range(1, N_STATES):
            for visited in (0, 1):
                q = [_action_value(values, state, visited, action) for action in (LEFT, RIGHT)]
                new[state, visited] = max(q)
                policy[state, visited] = int(np.argmax(q))
        if np.max(np.abs(new - values)) < 1e-13:
            values = new
            break
        values = new
    return float(values[START, 0]), policy


def transitions(state: int, action: int) -> list[tuple[float, int]]:
    """(probability, next state) pairs of one step from a non-terminal state."""
    if action == LEFT:
        return [(1.0, state - 1)]
    return [(RIGHT_SUCCESS, min(state + 1, FAR_END)), (1.0 - RIGHT_SUCCESS, state - 1)]


def terminal_reward(visited: int) -> float:
    return REWARD_AFTER_FAR_END if visited else REWARD_OTHERWISE


def _action_value(values: np.ndarray, state: int, visited: int, action: int) -> float:
    total = 0.0
    for probability, nxt in transitions(state, action):
        nxt_visited = int(visited or nxt == FAR_END)
        if nxt == TERMINAL:
            total += probability * terminal_reward(nxt_visited)
        else:
            total += probability * values[nxt, nxt_visited]
    return total


gym.register(id=ENV_ID, entry_point=StochasticDecisionProcess,
             max_episode_steps=MAX_EPISODE_STEPS)
