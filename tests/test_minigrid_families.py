"""MiniGrid beyond DoorKey: every supported family's goals come from its layouts' objects, are
masked out where absent, are reached by their kind, and are checked before a process starts.

Everything is played on minigrid's own environments and compared with minigrid's own encoding
of the grid; the layouts are solved by a planner that walks the grid (breadth-first over
position and facing) to each object in turn.
"""

from __future__ import annotations

import csv
import subprocess
from collections import deque

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
from minigrid.core.actions import Actions
from minigrid.core.constants import COLOR_NAMES, COLOR_TO_IDX, OBJECT_TO_IDX

from hdqn.actors.evaluate import VideoWriter, format_table, load_agent, play
from hdqn.common.agents import agent_named
from hdqn.common.config import (
    MINIGRID_FAMILIES,
    ConfigError,
    load_config,
    minigrid_tasks,
    to_dict,
)
from hdqn.common.domains import make_domain
from hdqn.common.domains.minigrid.env import TILE, GridEnv
from hdqn.common.domains.minigrid.families import DROP, FAMILIES
from hdqn.common.model.checkpoint import CheckpointError, save_checkpoint
from hdqn.learner.dqn import make_learners
from hdqn.learner.plots import (
    FIGURES,
    choices_per_row,
    chosen_goals,
    key_goals,
    read_scalars,
    summed_counts,
    write_plots,
)
from tests.conftest import hdqn_command

DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))
ONE_PER_FAMILY = {"DoorKey": "MiniGrid-DoorKey-6x6-v0", "Unlock": "MiniGrid-Unlock-v0",
                  "UnlockPickup": "MiniGrid-UnlockPickup-v0",
                  "BlockedUnlockPickup": "MiniGrid-BlockedUnlockPickup-v0",
                  "KeyCorridor": "MiniGrid-KeyCorridorS3R2-v0",
                  "MultiRoom": "MiniGrid-MultiRoom-N4-S5-v1"}
TASKS = sorted(minigrid_tasks())


def domain_for(env_id: str, available: str = "present"):
    return make_domain(load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}",
                                          f"minigrid.available={available}"]))


def expected_planes(env: GridEnv) -> np.ndarray:
    """The planes from minigrid's own encoding of the grid (independent of GridEnv)."""
    task, family = env.task, env.family
    encoded = task.grid.encode()  # (W, H, 3): object, colour, state
    objects, colours, states = (encoded[..., i].T for i in range(3))  # (H, W)
    planes = np.zeros((len(family.planes), task.height, task.width), np.uint8)
    planes[family.plane["wall"]] = objects == OBJECT_TO_IDX["wall"]
    for goal in family.goals:
        if goal.type == DROP:  # no plane of its own: the carried objects'
            continue
        here = (objects == OBJECT_TO_IDX[goal.type]) & (colours == COLOR_TO_IDX[goal.colour])
        if goal.type == "door":
            for state, code in (("open", 0), ("closed", 1), ("locked", 2)):
                planes[family.plane[f"{goal.name}_{state}"]] = here & (states == code)
        else:
            planes[family.plane[goal.name]] = here
    x, y = task.agent_pos
    planes[family.plane["agent_right"] + int(task.agent_dir), y, x] = 1
    if task.carrying is not None:
        carried = next(goal.name for goal in family.goals
                       if (goal.type, goal.colour) == (task.carrying.type, task.carrying.color))
        planes[family.plane[f"carrying_{carried}"]] = 1
    return planes


def expected_available(env: GridEnv, opened: np.ndarray | None = None) -> tuple[bool, ...]:
    """Per goal: an object of its type and colour lies on the grid (a door: one not open, nor
    in `opened`, the (W, H) cells where a door has been open in the episode); the drop goal:
    something is carried."""
    encoded = env.task.grid.encode()
    shut = (encoded[..., 2] != 0) & (True if opened is None else ~opened)
    return tuple(env.task.carrying is not None if goal.type == DROP else
                 bool(((encoded[..., 0] == OBJECT_TO_IDX[goal.type])
                       & (encoded[..., 1] == COLOR_TO_IDX[goal.colour])
                       & (shut | (goal.type != "door"))).any())
                 for goal in env.family.goals)


def open_doors(env: GridEnv) -> np.ndarray:
    """(W, H): where a door lies open."""
    encoded = env.task.grid.encode()
    return (encoded[..., 0] == OBJECT_TO_IDX["door"]) & (encoded[..., 2] == 0)


def goal_named(env: GridEnv, name: str) -> int:
    return [goal.name for goal in env.family.goals].index(name)


def present(env: GridEnv, kind: str) -> int:
    """The one goal of this type whose object the layout holds."""
    [goal] = [g for g, on in enumerate(expected_available(env)) if on
              and env.family.goals[g].type == kind]
    return goal


class Planner:
    """Plays a layout leg by leg, each step checked against minigrid's own grid: walk to face
    (or stand on) a cell, opening closed doors on the way, then pick up, toggle or drop."""

    def __init__(self, env: GridEnv, critic) -> None:
        self.env, self.task, self.critic = env, env.task, critic
        self.index = {action: i for i, action in enumerate(env.actions)}
        self.reached: list[str] = []
        self.events: list[str] = []
        self.reward, self.terminated, self.steps = 0.0, False, 0
        self.info: dict = {}
        self.masked_within_reach = 0  # steps where "attainable" masked a goal within reach

    def act(self, action: Actions) -> dict:
        state, reward, terminated, truncated, info = self.env.step(self.index[action])
        assert np.array_equal(state[0], expected_planes(self.env))
        if self.env.availability != "present":
            attainable = self.env.availability == "attainable"
            assert info["available"] == self.within_reach(attainable) or terminated
            self.masked_within_reach += attainable and info["available"] != self.within_reach()
        else:
            assert info["available"] == expected_available(self.env)
        assert not truncated
        for goal in range(len(self.env.family.goals)):
            verdict = self.critic.assess(goal, info, terminated)
            assert verdict.reached == (goal in info["reached"])
            assert verdict.intrinsic == (1.0 if verdict.reached else 0.0)
        self.reached += [self.env.family.goals[g].name for g in info["reached"]]
        self.events += info["events"]
        self.reward, self.terminated, self.info = reward, terminated, info
        self.steps += 1
        return info

    def within_reach(self, attainable: bool = False) -> tuple[bool, ...]:
        """Per goal: present, and there is a way to face one of its objects (to stand on its
        goal square), by this planner's own search. `attainable`: also one action takes that
        object once faced (a locked door: its key is carried; a key, ball or box where there
        is a drop goal: nothing is)."""
        carried = self.task.carrying
        can_drop = any(goal.type == DROP for goal in self.env.family.goals)

        def takes(kind, locked: bool) -> bool:
            if not attainable or kind.type == "goal":
                return True
            if kind.type == "door":
                return not locked or (carried is not None and carried.type == "key"
                                      and carried.color == kind.colour)
            return carried is None or not can_drop

        def reachable(goal: int) -> bool:
            kind = self.env.family.goals[goal]
            if kind.type == DROP:  # put down where the agent stands
                return True
            encoded = self.task.grid.encode()
            cells = zip(*np.nonzero((encoded[..., 0] == OBJECT_TO_IDX[kind.type])
                                    & (encoded[..., 1] == COLOR_TO_IDX[kind.colour])), strict=True)
            return any(takes(kind, encoded[x, y, 2] == 2) and self.search(
                self.facing((int(x), int(y)), onto=kind.type == "goal")) is not None
                for x, y in cells)
        return tuple(on and reachable(goal)
                     for goal, on in enumerate(expected_available(self.env)))

    def _passable(self, cell, blocked) -> bool:
        obj = self.task.grid.get(*cell)
        return cell not in blocked and (obj is None or obj.type == "goal" or (
            obj.type == "door" and not obj.is_locked))

    def search(self, arrived, start=None, blocked=frozenset()) -> list[Actions] | None:
        """The actions from `start` (the agent's pose) to the first pose `arrived` accepts."""
        start = start or (self.env.agent_cell, int(self.task.agent_dir))
        previous = {start: None}
        queue = deque([start])
        while queue:
            pose = queue.popleft()
            if arrived(*pose):
                path = []
                while previous[pose] is not None:
                    pose, action = previous[pose]
                    path.append(action)
                return path[::-1]
            (x, y), way = pose
            ahead = (x + DIRECTIONS[way][0], y + DIRECTIONS[way][1])
            moves = [(((x, y), (way - 1) % 4), Actions.left),
                     (((x, y), (way + 1) % 4), Actions.right)]
            if self._passable(ahead, blocked):
                moves.append(((ahead, way), Actions.forward))
            for nxt, action in moves:
                if nxt not in previous:
                    previous[nxt] = (pose, action)
                    queue.append(nxt)
        return None

    @staticmethod
    def facing(target, onto: bool = False):
        def arrived(cell, way) -> bool:
            ahead = (cell[0] + DIRECTIONS[way][0], cell[1] + DIRECTIONS[way][1])
            return cell == target if onto else ahead == target
        return arrived

    def walk(self, arrived) -> None:
        """Along the shortest way, planned again after each door opened on it."""
        for _ in range(50):
            path = self.search(arrived)
            assert path is not None, "no way there"
            for action in path:
                x, y = self.env.agent_cell
                dx, dy = DIRECTIONS[int(self.task.agent_dir)]
                ahead = self.task.grid.get(x + dx, y + dy)
                if action == Actions.forward and ahead is not None and ahead.type == "door" \
                        and not ahead.is_open:
                    self.act(Actions.toggle)
                    break
                self.act(action)
            else:
                return
        raise AssertionError("the walk met more than 50 closed doors")

    def take(self, goal: int) -> None:
        """Pick up goal's object, nearest first, as the domain's goal box shows it."""
        cell = self.env.goal_cells(goal)[0]
        self.walk(self.facing(cell))
        info = self.act(Actions.pickup)
        assert goal in info["reached"] and info["carrying"] == self.env.family.goals[goal].name

    def open(self, goal: int, cell) -> None:
        self.walk(self.facing(cell))
        assert goal in self.act(Actions.toggle)["reached"]

    def onto(self, goal: int) -> None:
        self.walk(self.facing(self.env.goal_cells(goal)[0], onto=True))
        assert goal in self.info["reached"]

    def drop(self, *keep: tuple) -> None:
        """Drop what is carried where the cells to face next stay in reach."""
        grid, carried = self.task.grid, self.task.carrying

        def free_ahead(cell, way) -> bool:
            ahead = (cell[0] + DIRECTIONS[way][0], cell[1] + DIRECTIONS[way][1])
            if grid.get(*ahead) is not None or ahead == cell:
                return False
            return all(self.search(self.facing(target), (cell, way), frozenset({ahead}))
                       is not None for target in keep)

        self.walk(free_ahead)
        x, y = self.env.agent_cell
        dx, dy = DIRECTIONS[int(self.task.agent_dir)]
        info = self.act(Actions.drop)
        assert info["carrying"] == "" and grid.get(x + dx, y + dy) is carried


def locked_door(env: GridEnv):
    return next((index % env.width, index // env.width)
                for index, obj in enumerate(env.task.grid.grid)
                if obj is not None and obj.type == "door" and obj.is_locked)


def solve(planner: Planner) -> list[str]:
    """Each family's solution, leg by leg; returns the goals the legs aim at, in order."""
    env = planner.env
    family = env.family.name
    if family == "MultiRoom":
        planner.onto(goal_named(env, "goal"))
        return ["goal"]
    aims = []
    if family == "BlockedUnlockPickup":
        ball = present(env, "ball")
        planner.take(ball)
        planner.drop(env.goal_cells(present(env, "key"))[0], locked_door(env))
        aims.append(env.family.goals[ball].name)
    key, door_cell = present(env, "key"), locked_door(env)
    door = goal_named(env, "door" if family == "DoorKey" else
                      f"{env.family.goals[key].colour}_door")
    planner.take(key)
    planner.open(door, door_cell)
    aims += [env.family.goals[key].name, env.family.goals[door].name]
    if family == "DoorKey":
        planner.onto(goal_named(env, "goal"))
        aims.append("goal")
    elif family != "Unlock":
        prize = present(env, env.family.solved_by)
        planner.drop(env.goal_cells(prize)[0])
        planner.take(prize)
        aims.append(env.family.goals[prize].name)
    return aims


@pytest.mark.parametrize("family", sorted(ONE_PER_FAMILY))
@pytest.mark.parametrize("seed", range(3))
def test_each_family_is_solved_goal_by_goal_each_reached_by_its_kind(family, seed):
    env_id = ONE_PER_FAMILY[family]
    grid = domain_for(env_id)
    env, critic = grid.make_env(seed), grid.make_critic()
    state, info = env.reset()
    critic.reset(info)
    assert np.array_equal(state[0], expected_planes(env))
    # The layout's own objects are the goals that may be chosen: the rest are masked out.
    assert tuple(critic.available(info)) == expected_available(env)
    assert sum(expected_available(env)) < len(grid.goal_names) or family == "DoorKey"
    planner = Planner(env, critic)
    aims = solve(planner)
    assert planner.terminated and planner.reward > 0
    # The legs' goals were reached in order (doors opened on the way are reached too).
    reached = iter(planner.reached)
    assert all(aim in reached for aim in aims), (aims, planner.reached)
    assert grid.solved_by in planner.events
    assert set(planner.events) <= set(grid.events)
    opened = [name for name in planner.reached if "door" in name]
    assert planner.events.count("door") == len(opened)


@pytest.mark.parametrize("family", sorted(ONE_PER_FAMILY))
def test_reachable_goals_are_those_the_agent_can_walk_up_to_and_a_locked_prize_waits(family):
    """With minigrid.available=reachable, every step's goals are those a search finds a way
    to; what a locked door (or an object in the way) hides is masked out until it opens."""
    grid = domain_for(ONE_PER_FAMILY[family], "reachable")
    env, critic = grid.make_env(1), grid.make_critic()
    _, info = env.reset()
    planner = Planner(env, critic)
    assert info["available"] == planner.within_reach()
    prize = env.family.solved_by
    hidden = [g for g in range(len(grid.goal_names)) if env.family.goals[g].type == prize
              and expected_available(env)[g]]
    if family not in ("Unlock", "MultiRoom"):  # the prize is the locked door; none is locked
        assert hidden and not any(info["available"][g] for g in hidden)
    aims = solve(planner)
    assert planner.terminated and planner.reward > 0 and aims[-1] in planner.reached


@pytest.mark.parametrize("family", sorted(ONE_PER_FAMILY))
def test_attainable_goals_are_those_one_action_takes_once_faced(family):
    """With minigrid.available=attainable (and the drop goal where the task can drop), every
    step's goals are those within reach that one action takes once faced: a locked door only
    while its key is carried, a key, ball or box only while nothing is."""
    drop = ["minigrid.drop_goal=true"] if Actions.drop in FAMILIES[family].actions else []
    grid = make_domain(load_config(None, ["run.domain=minigrid", "minigrid.available=attainable",
                                          f"minigrid.env_id={ONE_PER_FAMILY[family]}", *drop]))
    masked = 0
    for seed in range(3):
        env, critic = grid.make_env(seed), grid.make_critic()
        _, info = env.reset()
        planner = Planner(env, critic)
        assert info["available"] == planner.within_reach(attainable=True)
        aims = solve(planner)
        assert planner.terminated and planner.reward > 0 and aims[-1] in planner.reached
        masked += planner.masked_within_reach
    # Where a door is locked, some steps have a goal within reach that is not yet attainable.
    assert (masked > 0) == (family != "MultiRoom")


@pytest.mark.parametrize("env_id", TASKS)
def test_every_task_plays_minigrids_own_game_with_planes_read_exactly(env_id):
    ours, theirs = GridEnv(env_id), gym.make(env_id, disable_env_checker=True).unwrapped
    rng = np.random.default_rng(7)
    seen = set()
    for episode in range(3):
        state, info = ours.reset(seed=episode)
        theirs.reset(seed=episode)
        opened = open_doors(ours)  # doors do not move: a door's cell names it
        for _ in range(150):
            assert np.array_equal(state[0], expected_planes(ours))
            assert info["available"] == expected_available(ours, opened)
            action = int(rng.integers(len(ours.actions)))
            state, reward, terminated, truncated, info = ours.step(action)
            their = theirs.step(ours.actions[action])
            assert (reward, terminated, truncated) == tuple(their[1:4])
            assert ours.task.hash() == theirs.hash()
            assert {ours.family.goals[g].type for g in info["reached"]} == set(info["events"])
            first_opened = open_doors(ours) & ~opened
            assert ("door" in info["events"]) == first_opened.any()
            opened |= first_opened
            seen.update(info["events"])
            if terminated or truncated:
                break
    assert seen <= set(ours.family.events)


def test_the_actions_are_those_each_task_needs_drop_where_a_prize_waits_behind_a_key():
    needs_drop = {"UnlockPickup", "BlockedUnlockPickup", "KeyCorridor"}
    for name, family in FAMILIES.items():
        assert (Actions.drop in family.actions) == (name in needs_drop), name
        assert (Actions.pickup in family.actions) == (name != "MultiRoom"), name
        assert {Actions.left, Actions.right, Actions.forward, Actions.toggle} <= set(
            family.actions)
    assert set(FAMILIES) == set(MINIGRID_FAMILIES)


def test_goals_are_one_per_type_and_colour_named_plainly_where_a_family_has_one_colour():
    doorkey, corridor = FAMILIES["DoorKey"], FAMILIES["KeyCorridor"]
    assert [g.name for g in doorkey.goals] == ["key", "door", "goal"]
    assert doorkey.planes == ("wall", "key", "door_locked", "door_closed", "door_open", "goal",
                              "agent_right", "agent_down", "agent_left", "agent_up",
                              "carrying_key")
    names = [g.name for g in corridor.goals]
    assert len(names) == 18 and names[:6] == [f"{colour}_key" for colour in COLOR_NAMES]
    assert {"purple_door", "grey_ball"} <= set(names) and "goal" not in names
    assert "carrying_blue_ball" in corridor.planes and "carrying_blue_door" not in corridor.planes
    multiroom = FAMILIES["MultiRoom"]
    assert {g.type for g in multiroom.goals} == {"door", "goal"}


@pytest.mark.parametrize("env_id", ["MiniGrid-KeyCorridorS3R3-v0", "MiniGrid-MultiRoom-N6-v0",
                                    "MiniGrid-BlockedUnlockPickup-v0"])
def test_a_goals_mask_is_every_object_of_its_kind_and_networks_fit_the_grid(env_id):
    grid = domain_for(env_id)
    env = grid.make_env(2)
    states = []
    state, _ = env.reset()
    rng = np.random.default_rng(2)
    for _ in range(60):
        states.append(state)
        state, _, terminated, truncated, _ = env.step(int(rng.integers(len(env.actions))))
        if terminated or truncated:
            state, _ = env.reset()
    batch = torch.from_numpy(np.stack(states))
    family = env.family
    for goal in range(grid.n_goals):
        masks = grid.goal_masks(batch, torch.full((len(batch),), goal)).numpy()
        own = batch[:, 0, list(family.goal_planes(goal))].amax(dim=1).numpy()
        assert masks.dtype == np.uint8 and np.array_equal(masks, own)
    # Several doors of one colour: one goal, its mask every one of them.
    doors = [g for g in range(grid.n_goals) if family.goals[g].type == "door"]
    assert max(int(grid.goal_masks(batch[:1], torch.tensor([g])).sum()) for g in doors) >= 1
    planes, height, width = grid.shapes.frame
    assert (planes, height, width) == (len(family.planes), env.height, env.width)
    assert grid.shapes.n_actions == len(family.actions) and grid.n_goals == len(family.goals)
    q1 = grid.controller_network()(batch[:2], grid.goal_masks(batch[:2], torch.tensor([0, 1])))
    assert q1.shape == (2, len(family.actions))
    assert grid.state_network(grid.n_goals)(batch[:2]).shape == (2, grid.n_goals)


@pytest.mark.parametrize("family", ["UnlockPickup", "BlockedUnlockPickup", "KeyCorridor"])
def test_the_drop_goal_is_putting_down_what_is_carried_offered_only_while_something_is(family):
    """minigrid.drop_goal: one more goal, "drop", reached when the carried object is put down
    (its own event), available exactly while something is carried, its mask everywhere then
    and nowhere else; the planner's solution, checked step by step, reaches it at each drop."""
    grid = make_domain(load_config(None, ["run.domain=minigrid", "minigrid.drop_goal=true",
                                          f"minigrid.env_id={ONE_PER_FAMILY[family]}"]))
    plain = domain_for(ONE_PER_FAMILY[family])
    assert grid.goal_names == (*plain.goal_names, "drop") and grid.events[-1] == "drop"
    assert grid.shapes.frame == plain.shapes.frame  # no plane of its own
    env, critic = grid.make_env(3), grid.make_critic()
    drop = grid.goal_names.index("drop")
    _, info = env.reset()
    assert not info["available"][drop] and grid.goal_box(env, drop) is None
    planner = Planner(env, critic)
    held, masks = [], []
    original = planner.act

    def act(action):  # every step: the drop goal's mask is the carrying planes'
        info = original(action)
        state = torch.from_numpy(expected_planes(env)[None, None])
        masks.append(int(grid.goal_masks(state, torch.tensor([drop])).sum()))
        held.append(info["carrying"] != "")
        return info
    planner.act = act
    aims = solve(planner)
    assert planner.terminated and planner.reward > 0 and aims[-1] in planner.reached
    drops = 2 if family == "BlockedUnlockPickup" else 1  # the ball, then the key
    assert planner.reached.count("drop") == planner.events.count("drop") == drops
    assert masks == [env.height * env.width if carrying else 0 for carrying in held]


def test_the_drop_goal_is_refused_before_anything_starts_where_the_task_cannot_drop():
    for env_id in ("MiniGrid-DoorKey-5x5-v0", "MiniGrid-Unlock-v0",
                   "MiniGrid-MultiRoom-N2-S4-v0"):
        with pytest.raises(ConfigError, match=r"drop_goal: the \w+ family has no drop action"):
            load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}",
                               "minigrid.drop_goal=true"])
    with pytest.raises(ValueError, match="no drop goal"):
        FAMILIES["DoorKey"].with_drop_goal()


def test_the_goal_box_is_the_nearest_cell_of_the_goals_objects_and_none_when_carried():
    grid = domain_for("MiniGrid-UnlockPickup-v0")
    env, critic = grid.make_env(4), grid.make_critic()
    _, info = env.reset()
    key = present(env, "key")
    x, y = env.goal_cells(key)[0]
    assert grid.goal_box(env, key) == (y * TILE, x * TILE, (y + 1) * TILE, (x + 1) * TILE)
    absent = next(g for g, on in enumerate(info["available"]) if not on)
    assert grid.goal_box(env, absent) is None
    planner = Planner(env, critic)
    planner.take(key)
    assert grid.goal_box(env, key) is None and not planner.info["available"][key]
    assert grid.render(env).shape == (env.height * TILE, env.width * TILE, 3)


def test_the_task_is_checked_before_anything_starts(tmp_path):
    run_dir = tmp_path / "run"
    done = subprocess.run(hdqn_command(
        "train", "--profile", "test", "--domain", "minigrid", "--run-dir", str(run_dir),
        "--set", "minigrid.env_id=MiniGrid-LavaGapS5-v0"), capture_output=True, text=True,
        timeout=120)
    assert done.returncode == 2 and not run_dir.exists()
    [line] = done.stderr.strip().splitlines()
    assert "MiniGrid-LavaGapS5-v0" in line and "Traceback" not in done.stderr
    assert all(family in line for family in MINIGRID_FAMILIES)
    for env_id in ("BabyAI-KeyCorridorS3R1-v0", "MiniGrid-DoorKey-7x7-v0", "MiniGrid-Empty"):
        with pytest.raises(ConfigError, match="not a supported task"):
            load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}"])


def test_a_profile_never_changes_the_task_a_user_sets(tmp_path):
    def task(*overrides, path=None) -> str:
        return load_config(path, ["run.domain=minigrid", *overrides], "test").minigrid.env_id

    assert task() == "MiniGrid-DoorKey-5x5-v0"  # the test profile's own default
    assert task("minigrid.env_id=MiniGrid-UnlockPickup-v0") == "MiniGrid-UnlockPickup-v0"
    toml = tmp_path / "task.toml"
    toml.write_text('[minigrid]\nenv_id = "MiniGrid-KeyCorridorS3R1-v0"\n')
    assert task(path=toml) == "MiniGrid-KeyCorridorS3R1-v0"


def _checkpoint(directory, env_id: str):
    config = load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}"], "test")
    domain = make_domain(config)
    torch.manual_seed(0)
    learners = make_learners(agent_named("hdqn"), config.learner, domain, torch.device("cpu"))
    return save_checkpoint(directory, networks={name: learner.state_dict()
                                                for name, learner in learners.items()},
                           counters={"env_steps": 100, "param_version": 1},
                           schedule={"phase": 1, "epsilon": 1.0}, config=to_dict(config),
                           goal_names=domain.goal_names)


def test_a_checkpoint_refuses_a_task_of_another_goal_set(tmp_path):
    path = _checkpoint(tmp_path, "MiniGrid-UnlockPickup-v0")
    for other in ("MiniGrid-KeyCorridorS3R1-v0", "MiniGrid-DoorKey-5x5-v0"):
        with pytest.raises(CheckpointError, match="written for goals"):
            load_agent(path, [f"minigrid.env_id={other}"])
    assert load_agent(path).domain.goal_names == domain_for(
        "MiniGrid-UnlockPickup-v0").goal_names


def _red_rings(frame: np.ndarray, width: int, height: int, scale: int) -> list[tuple]:
    """Cells whose outline, drawn just outside the cell, is the goal box's red."""
    red = (frame[..., 0] > 170) & (frame[..., 1] < 80) & (frame[..., 2] < 80)
    rings = []
    size = TILE * scale
    for y in range(height):
        for x in range(width):
            top, left = y * size, x * size
            outer = red[max(0, top - scale):top + size + scale,
                        max(0, left - scale):left + size + scale]
            ring = np.ones(outer.shape, bool)
            ring[scale:-scale, scale:-scale] = False
            if outer.shape[0] > 2 * scale and outer.shape[1] > 2 * scale and \
                    outer[ring].mean() > 0.8:
                rings.append((x, y))
    return rings


@pytest.mark.parametrize("family", ["UnlockPickup", "KeyCorridor", "BlockedUnlockPickup",
                                    "MultiRoom"])
def test_eval_plays_every_family_and_draws_the_chosen_goals_box(family, tmp_path):
    agent = load_agent(_checkpoint(tmp_path, ONE_PER_FAMILY[family]))
    video = VideoWriter(tmp_path / "play.mp4", fps=15)
    scale = 2
    try:
        summaries = play(agent, 2, epsilon=0.5, seed=1, video=video, scale=scale,
                         max_steps=24)
    finally:
        video.close()
    assert len(summaries) == 2 and all(s.goals_chosen for s in summaries)
    frames = iio.imread(tmp_path / "play.mp4", index=None)
    assert len(frames) == sum(s.steps for s in summaries)
    env = agent.domain.make_env()
    rings = [_red_rings(frame, env.width, env.height, scale) for frame in frames[::4]]
    assert all(len(cells) <= 1 for cells in rings) and any(rings)
    table = format_table(summaries, agent.domain)
    chosen = {agent.domain.goal_names[g] for s in summaries for g in s.goals_chosen}
    assert all(any(line.startswith(name + " ") for line in table.splitlines())
               for name in chosen)


def test_plots_take_the_keys_of_every_colour_together_and_draw_the_goals_chosen(tmp_path):
    path = tmp_path / "metrics" / "scalars.csv"
    path.parent.mkdir()
    # Two reports as the learner writes them: a layout with a red key, then one with a blue.
    reports = [{"red_key": (4, 0.5), "blue_key": (0, None), "red_door": (2, 1.0)},
               {"red_key": (0, None), "blue_key": (2, 1.0), "red_door": (0, None)}]
    with open(path, "w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["wall_time", "step", "tag", "value"])
        for second, report in enumerate(reports):
            rows = {"actors/extrinsic_return": 0.5, "actors/episodes": 1.0}
            for name, (chosen, success) in report.items():
                rows[f"goals/chosen/{name}"] = chosen
                if success is not None:
                    rows[f"goals/success/{name}"] = success
            for tag, value in rows.items():
                out.writerow([f"{1e9 + second:.3f}", 100 * (second + 1), tag, value])
    scalars = read_scalars(path)
    assert key_goals(scalars) == ["red_key", "blue_key"]
    step, chosen, reached, rows = summed_counts(scalars, key_goals(scalars))
    assert step.tolist() == [100, 200] and chosen.tolist() == [4, 2]
    assert reached.tolist() == [2, 2]
    assert choices_per_row(scalars, rows).tolist() == [6, 2]
    assert chosen_goals(scalars) == ["red_key", "blue_key", "red_door"]
    assert [p.name for p in write_plots(scalars, tmp_path / "plots")] == list(FIGURES)
