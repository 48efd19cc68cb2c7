"""The internal critic of h-DQN on Montezuma's Revenge: <agent, reaches, entity>.

A goal is reached when the detected agent centre lies within `goal_radius_px` full-screen
pixels of the goal entity's centre (the authors' rule, 9 px). The intrinsic reward is
`goal_reward` on reaching, `death_penalty` on a step that loses a life (dying outranks reaching),
and 0 otherwise. A stale agent position (the agent not drawn this frame) reaches nothing.

A goal the agent already stands at is not one the meta-controller may choose: the authors'
code forbade re-picking the goal just reached, which otherwise pays the controller +1 for one
step of no effort and inflates that goal's success rate (epsilon1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from hdqn.common.algo.loop import Assessment
from hdqn.common.config import MontezumaConfig
from hdqn.common.domains.montezuma.goals import GoalSet

_INFO_KEYS = ("agent", "agent_visible", "life_lost", "events")


class InternalCritic:
    """Judges each step of an option against its goal from the environment's `info`."""

    def __init__(self, goals: GoalSet, cfg: MontezumaConfig) -> None:
        self.goals = goals
        self.radius = cfg.goal_radius_px
        self.goal_reward = cfg.goal_reward
        self.death_penalty = cfg.death_penalty
        self.step_cost = cfg.step_cost
        self._centres = [tuple(map(float, centre)) for centre in goals.centres]
        self._all = np.ones(len(goals), bool)
        self._all.setflags(write=False)
        self._reached_events = tuple(f"goal:{name}" for name in goals.names)

    def reset(self, info: Mapping[str, Any]) -> None:
        """Episode start. The critic keeps no state between steps; this checks the info."""
        missing = [key for key in _INFO_KEYS if key not in info]
        if missing:
            raise KeyError(f"the critic needs info keys {', '.join(missing)} from the "
                           f"environment (is it MontezumaEnv?)")

    def distance(self, goal: int, info: Mapping[str, Any]) -> float:
        """Full-screen pixels from the agent's centre to the goal entity's centre."""
        row, col = info["agent"]
        goal_row, goal_col = self._centres[goal]
        return math.hypot(row - goal_row, col - goal_col)

    def _at(self, goal: int, info: Mapping[str, Any]) -> bool:
        return bool(info["agent_visible"]) and self.distance(goal, info) <= self.radius

    def available(self, info: Mapping[str, Any]) -> np.ndarray:
        """Every goal but those the agent is already within reach of."""
        if not info["agent_visible"]:
            return self._all
        return np.array([not self._at(goal, info) for goal in range(len(self.goals))])

    def assess(self, goal: int, info: Mapping[str, Any], terminated: bool) -> Assessment:
        """Reward and whether `goal` is reached after this step; `terminated` ends the option
        in the hierarchical loop either way and does not change the verdict."""
        events = tuple(info["events"])
        if info["life_lost"]:
            return Assessment(self.death_penalty, False, events)
        if self._at(goal, info):
            return Assessment(self.goal_reward, True, (*events, self._reached_events[goal]))
        return Assessment(-self.step_cost, False, events)
