"""The deep h-DQN agent on Montezuma's Revenge: networks as the loop's Q-functions.

`montezuma_loop` builds the one hierarchical loop around N environments, their critics and the
local networks; the actor process, the benchmarks and `hdqn eval` all play through it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from hdqn.common.config import Config
from hdqn.common.critic import InternalCritic
from hdqn.common.goals import GoalMasks, GoalSet
from hdqn.common.hierarchy import (
    AdaptiveGoalEpsilon,
    AnnealedGoalEpsilon,
    GoalEpsilon,
    HierarchicalLoop,
    LinearSchedule,
    TransitionSink,
)
from hdqn.common.montezuma import N_ACTIONS, make_montezuma_env
from hdqn.common.networks import ControllerInference, ControllerQ, MetaQ


class NetworkQ:
    """The loop's Q-functions over the local networks, batched across environments.

    Q1 goes through `ControllerInference`, which always reads the controller's current
    parameters, so the actor may load new ones between any two steps.
    """

    def __init__(self, controller: ControllerQ, meta: MetaQ, masks: GoalMasks) -> None:
        self.controller, self.meta = controller, meta
        self.controller_inference = ControllerInference(controller, masks.all)

    @torch.inference_mode()
    def goal_values(self, states: Sequence[np.ndarray]) -> np.ndarray:
        return self.meta(torch.from_numpy(np.stack(states))).numpy()

    @torch.inference_mode()
    def action_values(self, states: Sequence[np.ndarray], goals: np.ndarray) -> np.ndarray:
        frames = torch.from_numpy(np.stack(states))
        goal_ids = torch.from_numpy(np.asarray(goals, np.int64))
        return self.controller_inference(frames, goal_ids).numpy()


def controller_epsilon(config: Config, n_goals: int) -> GoalEpsilon:
    """epsilon1,g as configured: the authors' adaptive rule, or the shared annealing."""
    ex = config.exploration
    if ex.epsilon1_mode == "adaptive":
        return AdaptiveGoalEpsilon(n_goals, ex.success_window, ex.epsilon1_floor)
    return AnnealedGoalEpsilon(LinearSchedule(ex.epsilon_start, ex.epsilon_end,
                                              ex.anneal_steps))


def montezuma_loop(config: Config, goals: GoalSet, controller: ControllerQ, meta: MetaQ,
                   sink: TransitionSink, epsilon2: Callable[[int], float], seed: int,
                   n_envs: int, epsilon1: GoalEpsilon | None = None) -> HierarchicalLoop:
    cfg = config.montezuma
    envs = [make_montezuma_env(cfg) for _ in range(n_envs)]
    critics = [InternalCritic(goals, cfg) for _ in range(n_envs)]
    return HierarchicalLoop(
        envs, critics, NetworkQ(controller, meta, GoalMasks(goals)), len(goals), N_ACTIONS,
        epsilon2=epsilon2, epsilon1=epsilon1 or controller_epsilon(config, len(goals)),
        sink=sink, rng=np.random.default_rng(seed), seed=seed)
