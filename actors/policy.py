"""The deep agents as the loop's Q-functions, and the loop every player runs.

`make_loop` builds the one hierarchical loop around N environments of a domain, their critics
and the local networks; the actor process, the benchmarks and `hdqn eval` all play through it.
h-DQN acts with Q2 over goals and Q1 over actions; flat DQN is the loop with one goal, the
task, and its Q over actions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from gymnasium.wrappers import TimeLimit
from torch import nn

from hdqn.common.algo.exploration import (
    AdaptiveGoalEpsilon,
    AnnealedGoalEpsilon,
    GoalEpsilon,
    LinearSchedule,
)
from hdqn.common.algo.loop import HierarchicalLoop, TaskCritic, TransitionSink
from hdqn.common.config import Config
from hdqn.common.domains import Domain
from hdqn.common.model.networks import ControllerInference


def make_networks(agent: str, domain: Domain) -> dict[str, nn.Module]:
    """The networks an agent acts with, by the names the learner broadcasts them under."""
    if agent == "dqn":
        return {"q": domain.state_network(domain.shapes.n_actions).eval()}
    return {"controller": domain.controller_network().eval(),
            "meta": domain.state_network(domain.n_goals).eval()}


class NetworkQ:
    """The loop's Q-functions over the local networks, batched across environments.

    Q1 goes through `ControllerInference` when the domain's goal masks are fixed, which reads
    the controller's current parameters on every call, so the actor may load new ones between
    any two steps.
    """

    def __init__(self, domain: Domain, networks: dict[str, nn.Module]) -> None:
        self.domain = domain
        self.flat = "q" in networks
        if self.flat:
            self.q = networks["q"]
            return
        self.controller, self.meta = networks["controller"], networks["meta"]
        masks = domain.static_goal_masks()
        self.fast = None if masks is None else ControllerInference(self.controller, masks)

    @torch.inference_mode()
    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        if self.flat:
            return np.zeros((len(states), 1))
        return self.meta(torch.from_numpy(np.stack(states))).numpy()

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goals: np.ndarray) -> np.ndarray:
        state = torch.from_numpy(np.stack(states))
        if self.flat:
            return self.q(state).numpy()
        goal = torch.from_numpy(np.asarray(goals, np.int64))
        if self.fast is not None:
            return self.fast(state, goal).numpy()
        return self.controller(state, self.domain.goal_masks(state, goal)).numpy()


def controller_epsilon(config: Config, n_goals: int) -> GoalEpsilon:
    """epsilon1,g as configured: the authors' adaptive rule, or the shared annealing."""
    ex = config.exploration
    if ex.epsilon1_mode == "adaptive":
        return AdaptiveGoalEpsilon(n_goals, ex.success_window, ex.epsilon1_floor)
    return AnnealedGoalEpsilon(LinearSchedule(ex.epsilon_start, ex.epsilon_end,
                                              ex.anneal_steps))


def make_loop(config: Config, domain: Domain, networks: dict[str, nn.Module],
              sink: TransitionSink, epsilon: Callable[[int], float], seed: int, n_envs: int,
              epsilon1: GoalEpsilon | None = None,
              max_episode_steps: int | None = None) -> HierarchicalLoop:
    """The loop of `config.run.agent` over `n_envs` new environments. `epsilon` is the
    learner's schedule: h-DQN's epsilon2, or flat DQN's epsilon over actions; `epsilon1`
    replaces h-DQN's controller exploration (evaluation plays at a fixed epsilon);
    `max_episode_steps` truncates episodes sooner than the domain does."""
    envs = [domain.make_env() for _ in range(n_envs)]
    if max_episode_steps is not None:
        envs = [TimeLimit(env, max_episode_steps) for env in envs]
    q = NetworkQ(domain, networks)
    if q.flat:
        return HierarchicalLoop(
            envs, [TaskCritic() for _ in envs], q, 1, domain.shapes.n_actions,
            epsilon2=lambda _step: 1.0, epsilon1=epsilon1 or AnnealedGoalEpsilon(epsilon),
            sink=sink, rng=np.random.default_rng(seed), seed=seed)
    return HierarchicalLoop(
        envs, [domain.make_critic() for _ in envs], q, domain.n_goals, domain.shapes.n_actions,
        epsilon2=epsilon, epsilon1=epsilon1 or controller_epsilon(config, domain.n_goals),
        sink=sink, rng=np.random.default_rng(seed), seed=seed,
        max_option_steps=domain.max_option_steps)
