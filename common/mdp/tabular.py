"""Tabular h-DQN and flat Q-learning on the six-state process (the paper's first experiment).

h-DQN runs the shared hierarchical loop with Q1(s, a; g) and Q2(s, g) as tables, updated online
from each transition the loop emits (the tabular form of updateParams). Goals are the six states;
the critic pays 1 when the controller reaches the goal state. The flat baseline is plain
Q-learning over (s, a) with the same learning rate, discount and epsilon schedule.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hdqn.common.algo.exploration import AnnealedGoalEpsilon, LinearSchedule, epsilon_greedy
from hdqn.common.algo.loop import (
    Assessment,
    ControllerTransition,
    EpisodeSummary,
    HierarchicalLoop,
    MetaTransition,
)
from hdqn.common.config import MdpConfig
from hdqn.common.mdp import env as sdp

N_GOALS = sdp.N_STATES
N_ACTIONS = 2
VISIT_STATES = (2, 3, 4, 5)  # s3..s6, as in the paper's Figure 4


class StateGoalCritic:
    """Intrinsic reward 1 when the controller arrives in its goal state."""

    def reset(self, info: Mapping[str, Any]) -> None:
        """Stateless: the goal test needs only the current step."""

    def assess(self, goal: int, info: Mapping[str, Any], terminated: bool) -> Assessment:
        reached = info["state"] == goal
        return Assessment(1.0 if reached else 0.0, reached, (f"goal:s{goal + 1}",) if reached
                          else ())

    def available(self, info: Mapping[str, Any]) -> None:
        """Every state may be a goal (the paper's setup)."""
        return None


@dataclass
class RunResult:
    episode_rewards: np.ndarray  # (episodes,) extrinsic return of each episode
    visits: np.ndarray  # (episodes, 4) visits to s3..s6 in each episode
    greedy_reward: float  # exact expected reward of the greedy learned policy
    steps: int


class TabularHDQN:
    """Q-tables for both levels; the loop's Q-functions and its sink at once."""

    def __init__(self, learning_rate: float, gamma: float, episodes: int) -> None:
        self.q1 = np.zeros((sdp.N_STATES, N_GOALS, N_ACTIONS))
        self.q2 = np.zeros((sdp.N_STATES, N_GOALS))
        self.lr, self.gamma = learning_rate, gamma
        self.episode_rewards = np.zeros(episodes)
        self.visits = np.zeros((episodes, len(VISIT_STATES)), dtype=np.int32)
        self.controller_updates = self.meta_updates = 0

    def goal_values(self, states: Sequence[int]) -> np.ndarray:
        return self.q2[np.asarray(states)]

    def action_values(self, states: Sequence[int], goals: np.ndarray) -> np.ndarray:
        return self.q1[np.asarray(states), goals]

    def controller_transition(self, t: ControllerTransition) -> None:
        bootstrap = 0.0 if t.done else self.gamma * self.q1[t.next_state, t.goal].max()
        error = t.intrinsic + bootstrap - self.q1[t.state, t.goal, t.action]
        self.q1[t.state, t.goal, t.action] += self.lr * error
        self.controller_updates += 1
        if t.episode < len(self.visits) and t.next_state in VISIT_STATES:
            self.visits[t.episode, t.next_state - VISIT_STATES[0]] += 1

    def meta_transition(self, t: MetaTransition) -> None:
        bootstrap = 0.0 if t.terminal else self.gamma * self.q2[t.end_state].max()
        error = t.extrinsic_return + bootstrap - self.q2[t.start_state, t.goal]
        self.q2[t.start_state, t.goal] += self.lr * error
        self.meta_updates += 1

    def episode_end(self, summary: EpisodeSummary) -> None:
        if summary.episode < len(self.episode_rewards):
            self.episode_rewards[summary.episode] = summary.extrinsic_return


def _schedule(cfg: MdpConfig) -> LinearSchedule:
    return LinearSchedule(cfg.epsilon_start, cfg.epsilon_end, cfg.anneal_steps)


def run_hdqn(cfg: MdpConfig, seed: int) -> tuple[RunResult, TabularHDQN]:
    agent = TabularHDQN(cfg.learning_rate, cfg.gamma, cfg.episodes)
    env = sdp.StochasticDecisionProcess()
    schedule = _schedule(cfg)
    loop = HierarchicalLoop([env], [StateGoalCritic()], agent, N_GOALS, N_ACTIONS,
                            epsilon2=schedule, epsilon1=AnnealedGoalEpsilon(schedule),
                            sink=agent, rng=np.random.default_rng(seed), seed=seed)
    loop.run(max_episodes=cfg.episodes)
    greedy = greedy_hierarchical_value(agent.q1, agent.q2)
    return RunResult(agent.episode_rewards, agent.visits, greedy, loop.total_steps), agent


def run_q_learning(cfg: MdpConfig, seed: int) -> tuple[RunResult, np.ndarray]:
    """Flat Q-learning over (s, a): same learning rate, discount and epsilon schedule."""
    rng = np.random.default_rng(seed)
    env = sdp.StochasticDecisionProcess()
    schedule = _schedule(cfg)
    q = np.zeros((sdp.N_STATES, N_ACTIONS))
    rewards = np.zeros(cfg.episodes)
    visits = np.zeros((cfg.episodes, len(VISIT_STATES)), dtype=np.int32)
    steps = 0
    for episode in range(cfg.episodes):
        state, _ = env.reset(seed=seed if episode == 0 else None)
        for _ in range(sdp.MAX_EPISODE_STEPS):
            action = int(epsilon_greedy(rng, np.array([schedule(steps)]), N_ACTIONS,
                                        lambda _rows, s=state: q[s][None])[0])
            nxt, reward, terminated, _, _ = env.step(action)
            bootstrap = 0.0 if terminated else cfg.gamma * q[nxt].max()
            q[state, action] += cfg.learning_rate * (reward + bootstrap - q[state, action])
            rewards[episode] += reward
            if nxt in VISIT_STATES:
                visits[episode, nxt - VISIT_STATES[0]] += 1
            state, steps = nxt, steps + 1
            if terminated:
                break
    greedy = greedy_flat_value(q)
    return RunResult(rewards, visits, greedy, steps), q


def _evaluate(chain_step, n_nodes: int, start: int, tolerance: float = 1e-13) -> float:
    """Expected total reward from `start` of a finite absorbing chain, by iteration.

    `chain_step(values) -> values` applies one Bellman backup of the fixed policy. A policy that
    cycles forever without reaching s1 earns nothing, which iteration from zero gets right.
    """
    values = np.zeros(n_nodes)
    for _ in range(1_000_000):
        new = chain_step(values)
        if np.max(np.abs(new - values)) < tolerance:
            return float(new[start])
        values = new
    return float(values[start])  # pragma: no cover - a backup that never settles


def greedy_hierarchical_value(q1: np.ndarray, q2: np.ndarray) -> float:
    """Exact expected extrinsic reward of the greedy h-DQN policy from s2.

    The hierarchical policy is Markov on (state, visited-s6, current goal): the meta-controller
    picks argmax Q2 when an option ends, the controller argmax Q1 given the goal.
    """
    meta = np.argmax(q2, axis=1)
    control = np.argmax(q1, axis=2)
    n = sdp.N_STATES

    def node(state: int, visited: int, goal: int) -> int:
        return (state * 2 + visited) * N_GOALS + goal

    def backup(values: np.ndarray) -> np.ndarray:
        new = np.zeros_like(values)
        for state in range(1, n):
            for visited in (0, 1):
                for goal in range(N_GOALS):
                    total = 0.0
                    for probability, nxt in sdp.transitions(state, int(control[state, goal])):
                        nxt_visited = int(visited or nxt == sdp.FAR_END)
                        if nxt == sdp.TERMINAL:
                            total += probability * sdp.terminal_reward(nxt_visited)
                            continue
                        nxt_goal = int(meta[nxt]) if nxt == goal else goal
                        total += probability * values[node(nxt, nxt_visited, nxt_goal)]
                    new[node(state, visited, goal)] = total
        return new

    return _evaluate(backup, n * 2 * N_GOALS, node(sdp.START, 0, int(meta[sdp.START])))


def greedy_flat_value(q: np.ndarray) -> float:
    """Exact expected reward of the greedy flat policy from s2."""
    policy = np.argmax(q, axis=1)

    def backup(values: np.ndarray) -> np.ndarray:
        new = np.zeros_like(values)
        for state in range(1, sdp.N_STATES):
            for visited in (0, 1):
                total = 0.0
                for probability, nxt in sdp.transitions(state, int(policy[state])):
                    nxt_visited = int(visited or nxt == sdp.FAR_END)
                    if nxt == sdp.TERMINAL:
                        total += probability * sdp.terminal_reward(nxt_visited)
                    else:
                        total += probability * values[nxt * 2 + nxt_visited]
                new[state * 2 + visited] = total
        return new

    return _evaluate(backup, sdp.N_STATES * 2, sdp.START * 2)
