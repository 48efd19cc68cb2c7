"""MiniGrid's tasks of keys, doors, balls, boxes and goal squares; reward only when solved.

The goals are the family's vocabulary of (object type, colour) (families.py): DoorKey's key,
door and goal; UnlockPickup's keys, doors and boxes of every colour; and so on. Each is read
exactly from the grid and reached by its kind: a key, ball or box when picked up, a door when
opened for the first time in the episode, the goal square when the agent stands on it; with
`minigrid.drop_goal`, also "drop", what is carried put down. A goal may be chosen while one of
its objects can still be reached (lies on the grid, a door of its kind not yet opened): the others,
absent from the layout or achieved, are masked out. A goal's mask is the planes of its objects
in the state itself (a door whatever its state), so masks need no table and follow the
objects. The network is two layers of 256 units over every plane of every cell
(`grid_torso`): the paper's Atari network is built to find entities in 84x84 screens, where
here every cell is one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from hdqn.common.algo.loop import Assessment
from hdqn.common.config import Config, MinigridConfig
from hdqn.common.domains import Box, Domain, GoalTable
from hdqn.common.domains.minigrid.env import TILE, GridEnv
from hdqn.common.domains.minigrid.families import Family
from hdqn.common.transport.messages import Shapes

if TYPE_CHECKING:
    import torch
    from torch import nn


class GridCritic:
    """Intrinsic reward 1 when the goal is reached (its object picked up, its door opened, its
    square stood on), -`step_cost` for every other step."""

    def __init__(self, family: Family, step_cost: float) -> None:
        self.names = tuple(goal.name for goal in family.goals)
        self.step_cost = step_cost

    def reset(self, info: dict[str, Any]) -> None:
        """Stateless: the grid says what is reached."""

    def assess(self, goal: int, info: dict[str, Any], terminated: bool) -> Assessment:
        events = tuple(info["events"])
        if goal in info["reached"]:
            return Assessment(1.0, True, (*events, f"goal:{self.names[goal]}"))
        return Assessment(-self.step_cost, False, events)

    def available(self, info: dict[str, Any]) -> np.ndarray:
        """The goals that can still be reached; all of them where none can (the task lost, a
        box toggled away, or just solved), so that an option is still chosen and runs out."""
        available = np.array(info["available"], bool)
        return available if available.any() else np.ones_like(available)


class MinigridDomain(Domain):
    name = "minigrid"
    pixel_scale = 1.0

    def __init__(self, cfg: MinigridConfig) -> None:
        self.cfg = cfg
        self.hidden = cfg.hidden
        probe = self.make_env()
        self.family = probe.family
        self.height, self.width = probe.height, probe.width
        frame = probe.observation_space.shape[1:]  # (planes, rows, columns) in the view
        probe.close()
        family = self.family
        self.goal_names = tuple(goal.name for goal in family.goals)
        self.events = family.events
        self.shapes = Shapes(frame, 1, len(family.actions), len(family.goals))
        self.reward_scale = cfg.reward_scale
        self.max_option_steps = cfg.option_limit_per_side * max(self.height, self.width)
        selection = np.zeros((len(family.goals), len(family.planes)), np.uint8)
        for goal in range(len(family.goals)):
            selection[goal, list(family.goal_planes(goal))] = 1
        self._selection = GoalTable(selection)

    @property
    def solved_by(self) -> str:
        """The event that solves the task (of `events`): the reward comes with it."""
        return self.family.solved_by

    def make_env(self, seed: int | None = None) -> GridEnv:
        return GridEnv(self.cfg.env_id, seed, self.cfg.view, self.cfg.available, self.cfg.view_side,
                       self.cfg.drop_goal)

    def make_critic(self) -> GridCritic:
        return GridCritic(self.family, self.cfg.step_cost)

    def torso(self, in_channels: int) -> nn.Sequential:
        from hdqn.common.model.networks import grid_torso

        return grid_torso(in_channels, *self.shapes.frame[1:], self.hidden)

    def goal_masks(self, state: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        planes = state[:, -1]  # (B, planes, H, W) of the newest frame
        return (planes * self._selection(goals)[:, :, None, None]).amax(dim=1)

    def render(self, env: Any) -> np.ndarray:
        return env.render()

    def goal_box(self, env: Any, goal: int) -> Box | None:
        """The cell of the goal's object nearest the agent (of those it may be reached at)."""
        cells = env.unwrapped.goal_cells(goal)
        if not cells:
            return None
        x, y = cells[0]
        return (y * TILE, x * TILE, (y + 1) * TILE, (x + 1) * TILE)


def make(config: Config) -> MinigridDomain:
    return MinigridDomain(config.minigrid)
