"""Flat DQN, the paper's Figure 6a baseline: one Q(s, a) over the state, learnt from D1 on the
extrinsic reward, with DQN's epsilon annealed from the start. It runs the hierarchical loop
with one goal, the task, that is never reached, so an option is an episode and D2 stays
empty."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from hdqn.common.agents import Agent, Network
from hdqn.common.algo.exploration import AnnealedGoalEpsilon, GoalEpsilon, LinearSchedule
from hdqn.common.algo.loop import TaskCritic
from hdqn.common.config import Config
from hdqn.common.domains import Domain


class FlatQ:
    """Q over actions; the one goal has no value to choose by."""

    def __init__(self, networks: Mapping[str, nn.Module]) -> None:
        self.q = networks["q"]
        self.device = self.q.head.weight.device

    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        return np.zeros((len(states), 1))

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goals: np.ndarray) -> np.ndarray:
        state = torch.from_numpy(np.stack(states)).to(self.device, non_blocking=True)
        return self.q(state).cpu().numpy()


class FlatDQN(Agent):
    name = "dqn"
    hierarchical = False
    networks: ClassVar[Mapping[str, Network]] = {"q": Network("flat")}

    def make_networks(self, domain: Domain) -> dict[str, nn.Module]:
        return {"q": domain.state_network(domain.shapes.n_actions)}

    def schedule(self, config: Config) -> LinearSchedule:
        ex = config.exploration
        return LinearSchedule(ex.epsilon_start, ex.epsilon_end, ex.dqn_anneal_steps)

    def loop_levels(self, config: Config, domain: Domain, n_envs: int,
                    epsilon: Callable[[int], float],
                    epsilon1: GoalEpsilon | None) -> dict[str, Any]:
        return {"critics": [TaskCritic() for _ in range(n_envs)], "n_goals": 1,
                "epsilon2": lambda _step: 1.0,
                "epsilon1": epsilon1 or AnnealedGoalEpsilon(epsilon)}

    def q_functions(self, domain: Domain, networks: Mapping[str, nn.Module]) -> FlatQ:
        return FlatQ(networks)


AGENT = FlatDQN()
