"""A DoorKey task of Farama's minigrid as h-DQN sees it: the whole grid as 0/1 planes.

The observation is one frame, the grid from above, as (planes, height, width) uint8 0/1 in
`PLANES` order: walls, the key where it lies, the door by its state (locked, closed, open), the
goal square, the agent on one of four planes by the way it faces, and a plane that is all 1
while the agent carries the key. The grid is fully observed and the carried key is drawn, so one
frame is the whole state (a stack of one). It is built from minigrid's own objects, read
exactly: the door keeps its plane while the agent stands in the doorway, and the key's plane is
empty while it is carried.

minigrid computes an egocentric view on every step; nothing here uses it, so it is skipped
(`gen_obs`), which makes a step some forty times cheaper and plays the same game. Actions are
the five DoorKey needs (left, right, forward, pickup, toggle): drop and done change nothing the
task needs. `info` of every reset and step holds: carrying (the key), door_open, door_locked,
at_goal, and events among "key" (picked up), "door" (opened) and "goal" (reached) for this step.
"""

from __future__ import annotations

import types
from typing import Any, ClassVar

import gymnasium as gym
import minigrid
import numpy as np
from gymnasium import spaces
from minigrid.core.actions import Actions

from hdqn.common.domains import FirstResetSeed

gym.register_envs(minigrid)

PLANES = ("wall", "key", "door_locked", "door_closed", "door_open", "goal", "agent_right",
          "agent_down", "agent_left", "agent_up", "carrying_key")
P = {name: index for index, name in enumerate(PLANES)}
ACTIONS = (Actions.left, Actions.right, Actions.forward, Actions.pickup, Actions.toggle)
TILE = 32  # pixels of a cell in rendered pictures


def make_task(env_id: str) -> Any:
    """minigrid's environment for `env_id` (a DoorKey task), without its egocentric view."""
    if not env_id.startswith("MiniGrid-DoorKey-"):
        raise ValueError(f"minigrid.env_id {env_id!r}: only the DoorKey tasks are supported "
                         f"(MiniGrid-DoorKey-5x5-v0 ... -16x16-v0)")
    try:
        task = gym.make(env_id, disable_env_checker=True).unwrapped
    except gym.error.Error as error:
        raise ValueError(f"minigrid.env_id {env_id!r}: {error}") from None
    task.gen_obs = types.MethodType(lambda self: None, task)
    return task


class DoorKeyEnv(gym.Env):
    """gymnasium API; observations uint8 (1, planes, height, width) of 0s and 1s."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, env_id: str, seed: int | None = None) -> None:
        self.task = make_task(env_id)
        self.render_mode = "rgb_array"
        self.height, self.width = self.task.height, self.task.width
        self.observation_space = spaces.Box(0, 1, (1, len(PLANES), self.height, self.width),
                                            np.uint8)
        self.action_space = spaces.Discrete(len(ACTIONS))
        self._first_seed = FirstResetSeed(seed)
        self._frame = np.zeros(self.observation_space.shape[1:], np.uint8)
        self._door: Any = None
        self._key: Any = None
        self.door_pos = (0, 0)
        self.goal_pos = (0, 0)
        self._over = True

    @property
    def key_pos(self) -> tuple[int, int] | None:
        """(x, y) of the key while it lies on the grid."""
        return None if self.carrying else tuple(int(v) for v in self._key.cur_pos)

    @property
    def carrying(self) -> bool:
        return self.task.carrying is not None

    def _find(self, kind: str) -> Any:
        return next(cell for cell in self.task.grid.grid if cell is not None
                    and cell.type == kind)

    def _draw(self) -> np.ndarray:
        """The dynamic planes over the static ones drawn at reset; returns a new frame."""
        frame = self._frame
        frame[P["key"]:P["door_open"] + 1] = 0
        frame[P["agent_right"]:] = 0
        if not self.carrying:
            x, y = self._key.cur_pos
            frame[P["key"], y, x] = 1
        door = self._door
        state = "door_open" if door.is_open else "door_locked" if door.is_locked else "door_closed"
        frame[P[state], self.door_pos[1], self.door_pos[0]] = 1
        x, y = self.task.agent_pos
        frame[P["agent_right"] + int(self.task.agent_dir), y, x] = 1
        if self.carrying:
            frame[P["carrying_key"]] = 1
        return frame[None].copy()

    def _info(self, events: tuple[str, ...]) -> dict[str, Any]:
        return {"carrying": self.carrying, "door_open": bool(self._door.is_open),
                "door_locked": bool(self._door.is_locked),
                "at_goal": tuple(int(v) for v in self.task.agent_pos) == self.goal_pos,
                "events": events}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        seed = self._first_seed.take(seed)
        super().reset(seed=seed)
        self.task.reset(seed=seed)
        self._door, self._key = self._find("door"), self._find("key")
        self.door_pos = tuple(int(v) for v in self._door.cur_pos)
        self.goal_pos = tuple(int(v) for v in self._find("goal").cur_pos)
        self._frame[:] = 0
        for index, cell in enumerate(self.task.grid.grid):
            if cell is not None and cell.type == "wall":
                self._frame[P["wall"], index // self.width, index % self.width] = 1
        self._frame[P["goal"], self.goal_pos[1], self.goal_pos[0]] = 1
        self._over = False
        return self._draw(), self._info(())

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._over:
            raise RuntimeError("the episode is over (or never began): call reset() first")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not (
                0 <= action < len(ACTIONS)):
            raise ValueError(f"action must be an integer in [0, {len(ACTIONS)}), got {action!r}")
        carried, opened = self.carrying, self._door.is_open
        _, reward, terminated, truncated, _ = self.task.step(ACTIONS[action])
        info = self._info(())
        events = []
        if self.carrying and not carried:
            events.append("key")
        if self._door.is_open and not opened:
            events.append("door")
        if info["at_goal"]:
            events.append("goal")
        info["events"] = tuple(events)
        self._over = bool(terminated or truncated)
        return self._draw(), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray:
        return self.task.get_frame(highlight=False, tile_size=TILE)

    def close(self) -> None:
        self.task.close()
