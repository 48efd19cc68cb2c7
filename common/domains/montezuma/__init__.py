"""Montezuma's Revenge, the paper's game: ALE screens, entity goals found by a detector.

States are 4 stacked 84x84 grayscale frames; the goals are the six entities of the first room
(the rope a seventh on request), each with a fixed mask of its box; the network is the DQN
convolution stack (the paper's Figure 4b).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from hdqn.common.config import Config, MontezumaConfig
from hdqn.common.domains import Box, Domain, GoalTable
from hdqn.common.domains.montezuma.critic import InternalCritic
from hdqn.common.domains.montezuma.env import FRAME_SIZE, N_ACTIONS, MontezumaEnv
from hdqn.common.domains.montezuma.goals import goal_mask_array, goal_set
from hdqn.common.transport.messages import Shapes

if TYPE_CHECKING:
    import torch
    from torch import nn


class MontezumaDomain(Domain):
    name = "montezuma"
    pixel_scale = 1.0 / 255.0
    hidden = 512
    events = ("key", "door")

    def __init__(self, cfg: MontezumaConfig) -> None:
        self.cfg = cfg
        self.goals = goal_set(cfg)
        self.goal_names = self.goals.names
        self.shapes = Shapes((FRAME_SIZE, FRAME_SIZE), cfg.frame_stack, N_ACTIONS,
                             len(self.goals))
        self.reward_scale = cfg.reward_scale
        self.max_option_steps = cfg.max_option_steps
        self._masks = GoalTable(goal_mask_array(self.goals))

    def make_env(self, seed: int | None = None) -> MontezumaEnv:
        return MontezumaEnv(self.cfg, seed)

    def make_critic(self) -> InternalCritic:
        return InternalCritic(self.goals, self.cfg)

    def torso(self, in_channels: int) -> nn.Sequential:
        from hdqn.common.model.networks import atari_torso

        return atari_torso(in_channels, self.hidden)

    def goal_masks(self, state: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self._masks(goals)

    def static_goal_masks(self) -> np.ndarray:
        return self._masks.array

    def render(self, env: Any) -> np.ndarray:
        return env.render()

    def goal_box(self, env: Any, goal: int) -> Box:
        return self.goals.entity_boxes[goal]


def make(config: Config) -> MontezumaDomain:
    return MontezumaDomain(config.montezuma)
