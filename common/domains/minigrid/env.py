"""A task of Farama's minigrid as h-DQN sees it: the whole grid as 0/1 planes.

The observation is one frame, the grid from above, as (planes, height, width) uint8 0/1 in the
order of the family's `planes` (families.py): walls, each goal's objects where they lie (a
door on the plane of its state), the goal square, the agent on one of four planes by the way it
faces, and per kind of object that can be carried a plane that is all 1 while it is. The grid
is fully observed and the carried object is drawn, so one frame is the whole state (a stack of
one). It is built from minigrid's own objects, read exactly: a door keeps its plane while the
agent stands in the doorway, and a carried object's plane is empty. A layout that holds an
object the family's vocabulary lacks is an error, never an object left out of the planes.

With `view="egocentric"` the same planes are drawn around the agent instead: the whole grid on
a square of side 2 x max(height, width) - 1 with the agent at its centre, turned so that it
faces up, and the cells beyond the grid walls. A place is then where it lies from the agent and
its way, which is what an action changes: the network sees "the key two cells ahead and one to
the left" the same in every layout.

minigrid computes a partial egocentric view on every step; nothing here uses it, so it is
skipped (`gen_obs`), which makes a step some forty times cheaper and plays the same game. The
actions are those the family's task needs. `info` of every reset and step holds: available (per
goal, whether one of its objects lies on the grid, a door of its kind not yet opened in the
episode, its goal square is there; with `available="reachable"`, and the agent can walk up to
it; with "attainable", and one action takes it once faced: a locked door's key is carried, hands
are empty for a key, ball or box where the drop goal can empty them; the drop goal: something
is carried), reached (the goals achieved on this step: an object of
the kind picked up, a door of the kind opened for the first time in the episode, the goal square
stood on, the carried object put down), carrying
(the carried object's goal name, or ""), at_goal, and events: the types achieved on this step
("key", "door", "goal", ..., "drop").
"""

from __future__ import annotations

import types
from typing import Any, ClassVar

import gymnasium as gym
import minigrid
import numpy as np
from gymnasium import spaces

from hdqn.common.config import AVAILABILITY, ConfigError, check_view_side, minigrid_family
from hdqn.common.domains import FirstResetSeed
from hdqn.common.domains.minigrid.families import DOOR_STATES, DROP, FAMILIES, Family

gym.register_envs(minigrid)

TILE = 32  # pixels of a cell in rendered pictures
Cell = tuple[int, int]  # (x, y)


def make_task(env_id: str, drop_goal: bool = False) -> tuple[Any, Family]:
    """minigrid's environment for `env_id`, without its egocentric view, and its family (with
    the drop goal where asked)."""
    try:
        family = FAMILIES[minigrid_family(env_id)]
    except ConfigError as error:
        raise ValueError(str(error)) from None
    family = family.with_drop_goal() if drop_goal else family
    task = gym.make(env_id, disable_env_checker=True).unwrapped
    task.gen_obs = types.MethodType(lambda self: None, task)
    return task, family


VIEWS = ("grid", "egocentric")


def view_side(view: str, height: int, width: int, side: int = 0) -> tuple[int, int]:
    """(height, width) of a frame of a grid of this size in this view; `side`: the egocentric
    square's, cropped (0: the whole grid's)."""
    if view not in VIEWS:
        raise ValueError(f"view: expected one of {', '.join(VIEWS)}, got {view!r}")
    check_view_side(view, side)
    whole = 2 * max(height, width) - 1
    return (height, width) if view == "grid" else (side or whole, side or whole)


class GridEnv(gym.Env):
    """gymnasium API; observations uint8 (1, planes, rows, columns) of 0s and 1s: the grid's
    height and width, or the egocentric square (`view_side`)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, env_id: str, seed: int | None = None, view: str = "grid",
                 available: str = "present", side: int = 0, drop_goal: bool = False) -> None:
        if available not in AVAILABILITY:
            raise ValueError(f"available: expected one of {', '.join(AVAILABILITY)}, "
                             f"got {available!r}")
        self.task, self.family = make_task(env_id, drop_goal)
        self.env_id = env_id
        self.view = view
        self.availability = available
        self.actions = self.family.actions
        self.render_mode = "rgb_array"
        self.height, self.width = self.task.height, self.task.width
        planes = len(self.family.planes)
        self.observation_space = spaces.Box(
            0, 1, (1, planes, *view_side(view, self.height, self.width, side)), np.uint8)
        self.action_space = spaces.Discrete(len(self.actions))
        self._first_seed = FirstResetSeed(seed)
        self._goal_of = {(goal.type, goal.colour): index
                         for index, goal in enumerate(self.family.goals)}
        self._planes_of = [self.family.goal_planes(goal)
                           for goal in range(len(self.family.goals))]
        self._carried_plane = {index: self.family.plane[f"carrying_{goal.name}"]
                               for index, goal in enumerate(self.family.goals) if goal.carriable}
        self._static = np.zeros((planes, self.height, self.width), np.uint8)  # walls, goal
        self._objects: list[Any] = []  # the layout's keys, balls, boxes and doors
        self._goals: list[int] = []  # each object's goal
        self._cells: list[Cell | None] = []  # where each lies; None: carried or gone
        # Per object: a door that has been open in this episode. Opening it is progress once: a
        # door shut and opened again (or another door of its colour opened) reaches nothing.
        self._opened: list[bool] = []
        self._goal_squares: dict[Cell, int] = {}
        self._drop_goal = next((index for index, goal in enumerate(self.family.goals)
                                if goal.type == DROP), None)
        self._over = True

    # --- what the layout holds --------------------------------------------------------
    def _read_layout(self) -> None:
        """The static planes and the objects of a new layout, each with its goal."""
        self._static[:] = 0
        self._objects, self._goals, self._cells, self._goal_squares = [], [], [], {}
        self._opened = []
        for index, obj in enumerate(self.task.grid.grid):
            if obj is None:
                continue
            cell = (index % self.width, index // self.width)
            if obj.type == "wall":
                self._static[0, cell[1], cell[0]] = 1
                continue
            goal = self._goal_of.get((obj.type, obj.color))
            if goal is None:
                raise RuntimeError(f"{self.env_id}: a layout holds a {obj.color} {obj.type}, "
                                   f"which the {self.family.name} family's goals lack")
            if obj.type == "goal":
                self._static[self._planes_of[goal][0], cell[1], cell[0]] = 1
                self._goal_squares[cell] = goal
            else:
                self._objects.append(obj)
                self._goals.append(goal)
                self._cells.append(cell)
                self._opened.append(obj.type == "door" and obj.is_open)

    def _follow_objects(self) -> None:
        """Where each object lies after a step: carried, dropped (minigrid sets cur_pos) or
        gone (a box toggled open leaves its contents, here nothing)."""
        grid = self.task.grid
        for index, obj in enumerate(self._objects):
            cell = self._cells[index]
            if cell is not None and grid.get(*cell) is obj:
                continue
            self._cells[index] = None
            if obj is not self.task.carrying and obj.cur_pos is not None:
                x, y = (int(v) for v in obj.cur_pos)
                if 0 <= x < self.width and 0 <= y < self.height and grid.get(x, y) is obj:
                    self._cells[index] = (x, y)

    @property
    def agent_cell(self) -> Cell:
        return tuple(int(v) for v in self.task.agent_pos)

    def goal_cells(self, goal: int) -> list[Cell]:
        """Where goal `goal`'s objects are, those it may be reached at first (a door not yet
        opened), nearest the agent first; [] when none is on the grid. The drop goal's: the
        agent's cell while it carries something."""
        ax, ay = self.agent_cell
        if goal == self._drop_goal:
            return [] if self.task.carrying is None else [(ax, ay)]
        squares = [cell for cell, g in self._goal_squares.items() if g == goal]
        placed = [(cell, opened) for g, cell, opened in zip(self._goals, self._cells,
                                                            self._opened, strict=True)
                  if g == goal and cell]
        shut = [cell for cell, opened in placed if not opened]
        cells = squares + (shut or [cell for cell, _ in placed])
        return sorted(cells, key=lambda c: (abs(c[0] - ax) + abs(c[1] - ay), c))

    # --- what the agent sees and is told ----------------------------------------------
    def _draw(self) -> np.ndarray:
        """A new frame: the objects and the agent over the static planes."""
        frame = self._static.copy()
        carried = self.task.carrying
        for obj, goal, cell in zip(self._objects, self._goals, self._cells, strict=True):
            if obj is carried:
                frame[self._carried_plane[goal]] = 1
            elif cell is not None:
                planes = self._planes_of[goal]
                plane = planes[_door_state(obj)] if obj.type == "door" else planes[0]
                frame[plane, cell[1], cell[0]] = 1
        x, y = self.agent_cell
        facing = int(self.task.agent_dir)  # minigrid's: 0 right, 1 down, 2 left, 3 up
        frame[self.family.plane["agent_right"] + facing, y, x] = 1
        if self.view == "grid":
            return frame[None]
        side = self.observation_space.shape[2]
        whole = max(side, 2 * max(self.height, self.width) - 1)
        centre = whole // 2
        around = np.zeros((frame.shape[0], whole, whole), np.uint8)
        around[0] = 1  # beyond the grid: walls
        top, left = centre - y, centre - x
        around[:, top:top + self.height, left:left + self.width] = frame
        # Turned about the centre (odd side) so that the agent's way points up; then cropped.
        turned = np.rot90(around, k=(facing + 1) % 4, axes=(1, 2))
        low = centre - side // 2
        return np.ascontiguousarray(turned[:, low:low + side, low:low + side])[None]

    def _reachable(self) -> set[Cell]:
        """The cells the agent can walk to: through empty cells, goal squares and doors it
        can open without a key; walls, locked doors and objects stop it."""
        grid, seen = self.task.grid, {self.agent_cell}
        frontier = [self.agent_cell]
        while frontier:
            x, y = frontier.pop()
            for cell in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if cell in seen or not (0 <= cell[0] < self.width and 0 <= cell[1] < self.height):
                    continue
                obj = grid.get(*cell)
                if obj is None or obj.type == "goal" or (obj.type == "door" and not obj.is_locked):
                    seen.add(cell)
                    frontier.append(cell)
        return seen

    def _available(self) -> tuple[bool, ...]:
        """Per goal: an object of it is present (a door not yet opened, the goal square); with
        availability "reachable", also next to or on a cell the agent can walk to; with
        "attainable", also one action away once faced: a locked door while its key is carried,
        a key, ball or box with empty hands where the drop goal can empty them."""
        reachable = self._reachable() if self.availability != "present" else None
        carried = self.task.carrying
        hands_full = carried is not None and self._drop_goal is not None

        def within_reach(cell: Cell) -> bool:
            x, y = cell
            return reachable is None or any(near in reachable for near in (
                cell, (x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)))

        def attainable(obj: Any) -> bool:
            if self.availability != "attainable":
                return True
            if obj.type == "door":
                return not obj.is_locked or (carried is not None and carried.type == "key"
                                             and carried.color == obj.color)
            return not hands_full

        available = [False] * len(self.family.goals)
        for cell, goal in self._goal_squares.items():
            available[goal] = available[goal] or reachable is None or cell in reachable
        for obj, goal, cell, opened in zip(self._objects, self._goals, self._cells,
                                           self._opened, strict=True):
            if cell is not None and not opened and within_reach(cell) and attainable(obj):
                available[goal] = True
        if self._drop_goal is not None:
            available[self._drop_goal] = carried is not None
        return tuple(available)

    def _info(self, reached: tuple[int, ...]) -> dict[str, Any]:
        goals = self.family.goals
        carried = self.task.carrying
        carrying = next((goals[g].name for obj, g in zip(self._objects, self._goals,
                                                         strict=True) if obj is carried), "")
        return {"available": self._available(), "reached": reached, "carrying": carrying,
                "at_goal": self.agent_cell in self._goal_squares,
                "events": tuple(dict.fromkeys(goals[g].type for g in reached))}

    # --- gymnasium --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        seed = self._first_seed.take(seed)
        super().reset(seed=seed)
        self.task.reset(seed=seed)
        self._read_layout()
        self._over = False
        return self._draw(), self._info(())

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._over:
            raise RuntimeError("the episode is over (or never began): call reset() first")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not (
                0 <= action < len(self.actions)):
            raise ValueError(f"action must be an integer in [0, {len(self.actions)}), "
                             f"got {action!r}")
        carried_before = self.task.carrying
        _, reward, terminated, truncated, _ = self.task.step(self.actions[action])
        self._follow_objects()
        reached = []
        carried = self.task.carrying
        for index, obj in enumerate(self._objects):
            picked = obj is carried and obj is not carried_before
            first_opened = obj.type == "door" and obj.is_open and not self._opened[index]
            self._opened[index] = self._opened[index] or first_opened
            if picked or first_opened:
                reached.append(self._goals[index])
        square = self._goal_squares.get(self.agent_cell)
        if square is not None:
            reached.append(square)
        if self._drop_goal is not None and carried_before is not None and carried is None:
            reached.append(self._drop_goal)
        self._over = bool(terminated or truncated)
        return (self._draw(), float(reward), bool(terminated), bool(truncated),
                self._info(tuple(reached)))

    def render(self) -> np.ndarray:
        return self.task.get_frame(highlight=False, tile_size=TILE)

    def close(self) -> None:
        self.task.close()


def _door_state(door: Any) -> int:
    """The index in DOOR_STATES of a door's state."""
    state = "open" if door.is_open else "locked" if door.is_locked else "closed"
    return DOOR_STATES.index(state)
