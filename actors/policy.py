"""The deep agents as the loop's Q-functions, and the loop every player runs.

`make_loop` builds the one hierarchical loop around N environments of a domain, their critics
and the local networks; the actor process, the benchmarks and `hdqn eval` all play through it.
The environments live in the calling process, or in worker processes (`EnvPool`).
h-DQN acts with Q2 over goals and Q1 over actions; flat DQN is the loop with one goal, the
task, and its Q over actions.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium.wrappers import TimeLimit
from torch import nn

from hdqn.actors.env_pool import EnvPool
from hdqn.common.algo.exploration import (
    AdaptiveGoalEpsilon,
    AnnealedGoalEpsilon,
    CappedGoalEpsilon,
    GoalEpsilon,
    LinearSchedule,
)
from hdqn.common.algo.loop import HierarchicalLoop, TaskCritic, TransitionSink
from hdqn.common.config import Config
from hdqn.common.domains import Domain
from hdqn.common.model.networks import ControllerInference


def make_networks(agent: str, domain: Domain,
                  device: torch.device | None = None) -> dict[str, nn.Module]:
    """The networks an agent acts with, by the names the learner broadcasts them under."""
    if agent == "dqn":
        networks = {"q": domain.state_network(domain.shapes.n_actions)}
    else:
        networks = {"controller": domain.controller_network(),
                    "meta": domain.state_network(domain.n_goals)}
    return {name: network.to(device or torch.device("cpu")).eval()
            for name, network in networks.items()}


class NetworkQ:
    """The loop's Q-functions over the local networks, batched across environments.

    Q1 goes through `ControllerInference` when the domain's goal masks are fixed, which reads
    the controller's current parameters on every call, so the actor may load new ones between
    any two steps.
    """

    def __init__(self, domain: Domain, networks: dict[str, nn.Module]) -> None:
        self.domain = domain
        self.device = next(iter(networks.values())).head.weight.device
        self.flat = "q" in networks
        if self.flat:
            self.q = networks["q"]
            return
        self.controller, self.meta = networks["controller"], networks["meta"]
        masks = domain.static_goal_masks()
        self.fast = None if masks is None else ControllerInference(self.controller, masks)

    def _batch(self, states: Sequence[np.ndarray]) -> torch.Tensor:
        return torch.from_numpy(np.stack(states)).to(self.device, non_blocking=True)

    @torch.inference_mode()
    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        if self.flat:
            return np.zeros((len(states), 1))
        return self.meta(self._batch(states)).cpu().numpy()

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goals: np.ndarray) -> np.ndarray:
        state = self._batch(states)
        if self.flat:
            return self.q(state).cpu().numpy()
        goal = torch.from_numpy(np.asarray(goals, np.int64)).to(self.device)
        if self.fast is not None:
            return self.fast(state, goal).cpu().numpy()
        return self.controller(state, self.domain.goal_masks(state, goal)).cpu().numpy()


def controller_epsilon(config: Config, n_goals: int) -> GoalEpsilon:
    """epsilon1,g as configured: the authors' adaptive rule, a shared annealing, or both."""
    ex = config.exploration
    schedule = LinearSchedule(ex.epsilon_start, ex.epsilon_end, ex.epsilon1_anneal_steps)
    adaptive = AdaptiveGoalEpsilon(n_goals, ex.success_window, ex.epsilon1_floor)
    if ex.epsilon1_mode == "adaptive":
        return adaptive
    if ex.epsilon1_mode == "anneal":
        return AnnealedGoalEpsilon(schedule)
    return CappedGoalEpsilon(adaptive, schedule)


def _new_env(domain: Domain, max_episode_steps: int | None) -> Any:
    """One environment of the domain (a module function: an env worker receives it pickled)."""
    env = domain.make_env()
    return env if max_episode_steps is None else TimeLimit(env, max_episode_steps)


def make_loop(config: Config, domain: Domain, networks: dict[str, nn.Module],
              sink: TransitionSink, epsilon: Callable[[int], float], seed: int, n_envs: int,
              epsilon1: GoalEpsilon | None = None, max_episode_steps: int | None = None,
              env_workers: int = 0) -> HierarchicalLoop:
    """The loop of `config.run.agent` over `n_envs` new environments. `epsilon` is the
    learner's schedule: h-DQN's epsilon2, or flat DQN's epsilon over actions; `epsilon1`
    replaces h-DQN's controller exploration (evaluation plays at a fixed epsilon);
    `max_episode_steps` truncates episodes sooner than the domain does; `env_workers` > 0
    steps the environments in that many processes (close the loop to end them)."""
    make_env = functools.partial(_new_env, domain, max_episode_steps)
    envs: Sequence[Any] | EnvPool = (EnvPool(make_env, n_envs, env_workers) if env_workers
                                     else [make_env() for _ in range(n_envs)])
    q = NetworkQ(domain, networks)
    if q.flat:
        levels = {"critics": [TaskCritic() for _ in range(n_envs)], "n_goals": 1,
                  "epsilon2": lambda _step: 1.0,
                  "epsilon1": epsilon1 or AnnealedGoalEpsilon(epsilon)}
    else:
        levels = {"critics": [domain.make_critic() for _ in range(n_envs)],
                  "n_goals": domain.n_goals, "epsilon2": epsilon,
                  "epsilon1": epsilon1 or controller_epsilon(config, domain.n_goals),
                  "max_option_steps": domain.max_option_steps}
    try:
        return HierarchicalLoop(envs, q=q, n_actions=domain.shapes.n_actions, sink=sink,
                                rng=np.random.default_rng(seed), seed=seed, **levels)
    except BaseException:  # the first resets failed: end the workers too
        if isinstance(envs, EnvPool):
            envs.close()
        raise
