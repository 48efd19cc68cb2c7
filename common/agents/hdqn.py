"""h-DQN: a meta-controller Q2(s, g) over goals, learnt from D2 at the options' timescale, and a
controller Q1(s, a; g) over actions, learnt from D1 on the critic's intrinsic reward; epsilon2
held at 1 through phase 1, then annealed; epsilon1 per goal as configured."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from hdqn.common.agents import Agent, Network
from hdqn.common.algo.exploration import (
    AdaptiveGoalEpsilon,
    AnnealedGoalEpsilon,
    CappedGoalEpsilon,
    GoalEpsilon,
    LinearSchedule,
)
from hdqn.common.config import Config
from hdqn.common.domains import Domain
from hdqn.common.model.networks import ControllerInference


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


class HierarchicalQ:
    """Q2 over goals and Q1 over actions, batched across environments. Q1 goes through
    `ControllerInference` when the domain's goal masks are fixed; it reads the controller's
    current parameters on every call, so new ones may be loaded between any two steps."""

    def __init__(self, domain: Domain, networks: Mapping[str, nn.Module]) -> None:
        self.domain = domain
        self.controller, self.meta = networks["controller"], networks["meta"]
        self.device = self.meta.head.weight.device
        masks = domain.static_goal_masks()
        self.fast = None if masks is None else ControllerInference(self.controller, masks)

    def _batch(self, states: Sequence[np.ndarray]) -> torch.Tensor:
        return torch.from_numpy(np.stack(states)).to(self.device, non_blocking=True)

    @torch.inference_mode()
    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        return self.meta(self._batch(states)).cpu().numpy()

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goals: np.ndarray) -> np.ndarray:
        state = self._batch(states)
        goal = torch.from_numpy(np.asarray(goals, np.int64)).to(self.device)
        if self.fast is not None:
            return self.fast(state, goal).cpu().numpy()
        return self.controller(state, self.domain.goal_masks(state, goal)).cpu().numpy()


class HDQN(Agent):
    name = "hdqn"
    hierarchical = True
    networks: ClassVar[Mapping[str, Network]] = {"controller": Network("controller"),
                                                 "meta": Network("meta")}

    def make_networks(self, domain: Domain) -> dict[str, nn.Module]:
        return {"controller": domain.controller_network(),
                "meta": domain.state_network(domain.n_goals)}

    def schedule(self, config: Config) -> LinearSchedule:
        ex = config.exploration
        return LinearSchedule(ex.epsilon_start, ex.epsilon_end, ex.anneal_steps,
                              hold=ex.phase1_steps)

    def phase1_steps(self, config: Config) -> int:
        return config.exploration.phase1_steps

    def learns_now(self, network: str, phase: int, config: Config) -> bool:
        return not (network == "meta" and phase == 1
                    and config.learner.pretrain_controller_only)

    def loop_levels(self, config: Config, domain: Domain, n_envs: int,
                    epsilon: Callable[[int], float],
                    epsilon1: GoalEpsilon | None) -> dict[str, Any]:
        return {"critics": [domain.make_critic() for _ in range(n_envs)],
                "n_goals": domain.n_goals, "epsilon2": epsilon,
                "epsilon1": epsilon1 or controller_epsilon(config, domain.n_goals),
                "max_option_steps": domain.max_option_steps}

    def q_functions(self, domain: Domain, networks: Mapping[str, nn.Module]) -> HierarchicalQ:
        return HierarchicalQ(domain, networks)


AGENT = HDQN()
