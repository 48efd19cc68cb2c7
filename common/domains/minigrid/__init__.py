"""MiniGrid's DoorKey tasks: pick up the key, open the door, reach the goal; reward only there.

The goals are the task's entities, read exactly from the grid: the key (reached when picked
up), the door (when open) and the goal square (when the agent stands on it, which ends the
episode). A goal already achieved cannot be chosen: the key while carried, the door while open.
A goal's mask is the plane of its entity in the state itself (the key where it lies, the door
whatever its state, the goal square), so masks need no table and follow the entities. The
network is two layers of 256 units over every plane of every cell (`grid_torso`): the paper's
Atari network is built to find entities in 84x84 screens, where here every cell is one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from hdqn.common.algo.loop import Assessment
from hdqn.common.config import Config, MinigridConfig
from hdqn.common.domains import Box, Domain
from hdqn.common.domains.minigrid.env import ACTIONS, PLANES, TILE, DoorKeyEnv, P
from hdqn.common.model.networks import grid_torso
from hdqn.common.transport.messages import Shapes

GOALS = ("key", "door", "goal")
GOAL_PLANES = {"key": ("key",), "door": ("door_locked", "door_closed", "door_open"),
               "goal": ("goal",)}


class DoorKeyCritic:
    """Intrinsic reward 1 when the goal is achieved (key carried, door open, goal square),
    -`step_cost` for every other step."""

    def __init__(self, step_cost: float) -> None:
        self.step_cost = step_cost

    def reset(self, info: dict[str, Any]) -> None:
        """Stateless: the grid says what is achieved."""

    def assess(self, goal: int, info: dict[str, Any], terminated: bool) -> Assessment:
        reached = (info["carrying"], info["door_open"], info["at_goal"])[goal]
        events = tuple(info["events"])
        if reached:
            return Assessment(1.0, True, (*events, f"goal:{GOALS[goal]}"))
        return Assessment(-self.step_cost, False, events)

    def available(self, info: dict[str, Any]) -> np.ndarray:
        return np.array([not info["carrying"], not info["door_open"], True])


class MinigridDomain(Domain):
    name = "minigrid"
    goal_names = GOALS
    pixel_scale = 1.0
    events = ("key", "door", "goal")

    def __init__(self, cfg: MinigridConfig) -> None:
        self.cfg = cfg
        self.hidden = cfg.hidden
        probe = DoorKeyEnv(cfg.env_id)
        self.height, self.width = probe.height, probe.width
        probe.close()
        self.shapes = Shapes((len(PLANES), self.height, self.width), 1, len(ACTIONS), len(GOALS))
        self.reward_scale = cfg.reward_scale
        self.max_option_steps = cfg.option_limit_per_side * max(self.height, self.width)
        selection = np.zeros((len(GOALS), len(PLANES)), np.uint8)
        for goal, name in enumerate(GOALS):
            selection[goal, [P[plane] for plane in GOAL_PLANES[name]]] = 1
        self._selection = torch.from_numpy(selection)
        self._on: dict[torch.device, torch.Tensor] = {}

    def make_env(self, seed: int | None = None) -> DoorKeyEnv:
        return DoorKeyEnv(self.cfg.env_id, seed)

    def make_critic(self) -> DoorKeyCritic:
        return DoorKeyCritic(self.cfg.step_cost)

    def torso(self, in_channels: int) -> nn.Sequential:
        return grid_torso(in_channels, self.height, self.width, self.hidden)

    def goal_masks(self, state: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        selection = self._on.get(state.device)
        if selection is None:
            selection = self._on[state.device] = self._selection.to(state.device)
        planes = state[:, -1]  # (B, planes, H, W) of the newest frame
        return (planes * selection[goals][:, :, None, None]).amax(dim=1)

    def render(self, env: Any) -> np.ndarray:
        return env.render()

    def goal_box(self, env: Any, goal: int) -> Box | None:
        cell = (env.unwrapped.key_pos, env.unwrapped.door_pos, env.unwrapped.goal_pos)[goal]
        if cell is None:
            return None
        x, y = cell
        return (y * TILE, x * TILE, (y + 1) * TILE, (x + 1) * TILE)


def make(config: Config) -> MinigridDomain:
    return MinigridDomain(config.minigrid)
