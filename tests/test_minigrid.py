"""MiniGrid's DoorKey as h-DQN sees it: planes read exactly from the grid, goals that follow the
task's entities, the same game as minigrid's own environment."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest
import torch
from minigrid.core.actions import Actions

from hdqn.common.config import ConfigError, load_config
from hdqn.common.domains import make_domain
from hdqn.common.domains.minigrid.env import GridEnv
from hdqn.common.domains.minigrid.families import FAMILIES

DOORKEY = FAMILIES["DoorKey"]
PLANES, P = DOORKEY.planes, DOORKEY.plane
KEY, DOOR, GOAL = range(3)

LEFT, RIGHT, FORWARD, PICKUP, TOGGLE = range(5)
DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def domain(env_id: str = "MiniGrid-DoorKey-8x8-v0"):
    return make_domain(load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}"]))


def expected_planes(env: GridEnv) -> np.ndarray:
    """The planes from minigrid's own encoding of the grid (independent of GridEnv)."""
    task = env.task
    encoded = task.grid.encode()  # (W, H, 3): object, colour, state
    objects, states = encoded[..., 0].T, encoded[..., 2].T  # (H, W)
    planes = np.zeros((len(PLANES), task.height, task.width), np.uint8)
    planes[P["wall"]] = objects == 2
    planes[P["key"]] = objects == 5
    for name, state in (("door_open", 0), ("door_closed", 1), ("door_locked", 2)):
        planes[P[name]] = (objects == 4) & (states == state)
    planes[P["goal"]] = objects == 8
    x, y = task.agent_pos
    planes[P["agent_right"] + int(task.agent_dir), y, x] = 1
    planes[P["carrying_key"]] = task.carrying is not None
    return planes


def route(env: GridEnv):
    """Actions that solve the layout, to be taken as they come: face the key, pick it up, face
    the door, open it, walk through and on to the goal; each leg planned by breadth-first search
    over (x, y, facing) on the grid as the previous legs left it."""
    task = env.task

    def passable(cell, door_open: bool) -> bool:
        obj = task.grid.get(*cell)
        return obj is None or obj.type == "goal" or (obj.type == "door" and door_open)

    def walk(target, door_open: bool, onto: bool) -> list[int]:
        start = (tuple(int(v) for v in task.agent_pos), int(task.agent_dir))
        previous = {start: None}
        queue = deque([start])
        while queue:
            (cell, way) = queue.popleft()
            ahead = (cell[0] + DIRECTIONS[way][0], cell[1] + DIRECTIONS[way][1])
            if (onto and cell == target) or (not onto and ahead == target):
                path = []
                node = (cell, way)
                while previous[node] is not None:
                    node, action = previous[node]
                    path.append(action)
                return path[::-1]
            moves = [((cell, (way - 1) % 4), LEFT), ((cell, (way + 1) % 4), RIGHT)]
            if passable(ahead, door_open):
                moves.append(((ahead, way), FORWARD))
            for nxt, action in moves:
                if nxt not in previous:
                    previous[nxt] = ((cell, way), action)
                    queue.append(nxt)
        raise AssertionError(f"no way to {target}")

    yield from walk(env.goal_cells(KEY)[0], False, onto=False)
    yield PICKUP
    yield from walk(env.goal_cells(DOOR)[0], False, onto=False)
    yield TOGGLE
    yield from walk(env.goal_cells(GOAL)[0], True, onto=True)


@pytest.mark.parametrize("env_id", ["MiniGrid-DoorKey-5x5-v0", "MiniGrid-DoorKey-8x8-v0"])
def test_planes_are_the_grid_read_exactly_through_random_play(env_id):
    env = GridEnv(env_id, seed=3)
    rng = np.random.default_rng(3)
    state, _ = env.reset()
    seen_carrying = False
    for _ in range(3000):
        assert np.array_equal(state[0], expected_planes(env))
        state, _, terminated, truncated, info = env.step(int(rng.integers(len(env.actions))))
        if info["carrying"]:
            seen_carrying = True
            assert state[0, P["key"]].sum() == 0 and state[0, P["carrying_key"]].all()
        if terminated or truncated:
            state, _ = env.reset()
    assert seen_carrying
    env.close()


def test_skipping_the_egocentric_view_plays_minigrids_own_game():
    ours, theirs = GridEnv("MiniGrid-DoorKey-8x8-v0"), gym.make(
        "MiniGrid-DoorKey-8x8-v0").unwrapped
    rng = np.random.default_rng(5)
    for episode in range(20):
        ours.reset(seed=episode)
        theirs.reset(seed=episode)
        for _ in range(200):
            action = int(rng.integers(len(ours.actions)))
            _, reward, terminated, truncated, _ = ours.step(action)
            _, their_reward, their_end, their_cut, _ = theirs.step(ours.actions[action])
            assert (reward, terminated, truncated) == (their_reward, their_end, their_cut)
            assert ours.task.hash() == theirs.hash()
            if terminated or truncated:
                break


@pytest.mark.parametrize("seed", range(6))
def test_a_solved_layout_fires_key_door_and_goal_in_order(seed):
    grid = domain()
    env, critic = grid.make_env(seed), grid.make_critic()
    _, info = env.reset()
    critic.reset(info)
    assert critic.available(info).tolist() == [True, True, True]
    reached, events, doorway = [], [], False
    for action in route(env):
        state, reward, terminated, _, info = env.step(action)
        x, y = env.task.agent_pos
        # In the doorway the door keeps its plane under the agent.
        if (x, y) == env.goal_cells(DOOR)[0]:
            doorway = True
            assert state[0, P["door_open"], y, x] == 1 and state[0, P["agent_right"]:P[
                "agent_up"] + 1, y, x].sum() == 1
        else:
            assert np.array_equal(state[0], expected_planes(env))
        events += info["events"]
        reached += [grid.goal_names[g] for g in range(3) if critic.assess(g, info, terminated)
                    .reached and grid.goal_names[g] not in reached]
    assert doorway and events == ["key", "door", "goal"] and reached == ["key", "door", "goal"]
    assert terminated and 0.9 < reward <= 1.0
    assert critic.available(info).tolist() == [False, False, True]
    assert critic.assess(2, info, True).intrinsic == 1.0


def test_a_door_is_reached_once_so_shutting_and_reopening_it_is_no_goal_reached():
    """Opening a door is progress once: else a controller is paid for toggling it twice."""
    env = GridEnv("MiniGrid-DoorKey-5x5-v0", seed=2)
    env.reset()
    for action in route(env):
        *_, info = env.step(action)
        if action == TOGGLE:
            break
    assert info["reached"] == (DOOR,) and info["events"] == ("door",)
    for expected_open in (False, True, False, True):  # shut, open, shut, open again
        *_, info = env.step(TOGGLE)
        assert env.task.grid.get(*env.goal_cells(DOOR)[0]).is_open == expected_open
        assert info["reached"] == () and info["events"] == ()
        assert info["available"] == (False, False, True)  # the door's goal stays achieved
    env.close()


def test_goal_masks_are_their_entities_planes_and_follow_the_key():
    grid = domain()
    env = grid.make_env(0)
    state, _ = env.reset()
    states = [state]
    for action in route(env):
        state, *_ = env.step(action)
        states.append(state)
    batch = torch.from_numpy(np.stack(states))
    for goal, name in enumerate(grid.goal_names):
        masks = grid.goal_masks(batch, torch.full((len(batch),), goal)).numpy()
        assert masks.dtype == np.uint8 and masks.shape == (len(batch), env.height, env.width)
        cells = [set(zip(*np.nonzero(mask), strict=True)) for mask in masks]
        if name == "key":
            assert cells[0] == {tuple(np.argwhere(states[0][0, P["key"]])[0])}
            assert cells[-1] == set()  # carried: nowhere on the grid
        elif name == "door":
            (x, y), = env.goal_cells(DOOR)
            assert all(c == {(y, x)} for c in cells)
        else:
            (x, y), = env.goal_cells(GOAL)
            assert all(c == {(y, x)} for c in cells)


def test_the_domain_has_the_grids_shapes_and_a_network_that_fits():
    small = domain("MiniGrid-DoorKey-5x5-v0")
    assert small.shapes.frame == (len(PLANES), 5, 5) and small.shapes.stack == 1
    assert small.shapes.n_actions == 5 and small.n_goals == 3
    assert small.max_option_steps == 20
    state = torch.zeros(2, 1, len(PLANES), 5, 5, dtype=torch.uint8)
    assert small.controller_network()(state, torch.zeros(2, 5, 5, dtype=torch.uint8)).shape \
        == (2, 5)
    assert small.state_network(3)(state).shape == (2, 3)
    env = small.make_env(1)
    env.reset()
    picture = small.render(env)
    top, left, bottom, right = small.goal_box(env, 2)
    assert picture.shape == (160, 160, 3) and (bottom - top, right - left) == (32, 32)


def test_only_supported_tasks_and_valid_actions_are_taken():
    with pytest.raises(ValueError, match="not a supported task"):
        GridEnv("MiniGrid-Empty-8x8-v0")
    env = GridEnv("MiniGrid-DoorKey-5x5-v0", seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset()
    with pytest.raises(ValueError, match=r"action must be an integer in \[0, 5\)"):
        env.step(int(Actions.done))


def test_the_egocentric_view_is_the_grid_around_the_agent_turned_to_its_way():
    """Through random play on 8x8: every cell of the grid lies in the view where it lies from
    the agent (ahead is up, its left is left), the agent at the centre, beyond the grid walls;
    and the domain's network takes the view's square. Cropped (`view_side`), it is the
    middle of that square; wider than the grid, walls beyond."""
    rng = np.random.default_rng(4)
    env_id = "MiniGrid-DoorKey-8x8-v0"
    ego, grid = GridEnv(env_id, 3, "egocentric"), GridEnv(env_id, 3, "grid")
    near, wide = GridEnv(env_id, 3, "egocentric", side=7), GridEnv(env_id, 3, "egocentric",
                                                                    side=19)
    (seen, _), (above, _), (close, _), (far, _) = ego.reset(), grid.reset(), near.reset(), \
        wide.reset()
    side, centre = 2 * 8 - 1, 7
    assert seen.shape == (1, len(ego.family.planes), side, side)
    ways = [np.array(v) for v in ((1, 0), (0, 1), (-1, 0), (0, -1))]  # minigrid's 0..3
    for _ in range(200):
        facing = int(ego.task.agent_dir)
        ahead, left = ways[facing], ways[(facing - 1) % 4]
        agent = np.array(ego.task.agent_pos)
        for x in range(8):
            for y in range(8):
                offset = np.array((x, y)) - agent
                row, column = centre - offset @ ahead, centre - offset @ left
                assert np.array_equal(seen[0, :, row, column], above[0, :, y, x])
        assert seen[0, 0, 0, 0] == 1 or seen[0, 0, -1, -1] == 1  # beyond the grid: walls
        assert np.array_equal(close, seen[:, :, 4:11, 4:11])
        assert np.array_equal(far[:, :, 2:17, 2:17], seen) and far[0, 0, [0, 1, -2, -1]].all()
        action = int(rng.integers(len(ego.actions)))
        (seen, *_, done, cut, _), (above, *_) = ego.step(action), grid.step(action)
        (close, *_), (far, *_) = near.step(action), wide.step(action)
        if done or cut:
            (seen, _), (above, _), (close, _), (far, _) = ego.reset(), grid.reset(), \
                near.reset(), wide.reset()
    config = load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}",
                                "minigrid.view=egocentric"])
    domain = make_domain(config)
    assert domain.shapes.frame == (len(ego.family.planes), side, side)
    torso = domain.torso(len(ego.family.planes))
    assert torso(torch.zeros(2, *domain.shapes.frame)).shape == (2, config.minigrid.hidden)
    cropped = make_domain(load_config(None, ["run.domain=minigrid", f"minigrid.env_id={env_id}",
                                             "minigrid.view=egocentric", "minigrid.view_side=7"]))
    assert cropped.shapes.frame == (len(ego.family.planes), 7, 7)
    for wrong in (["minigrid.view=egocentric", "minigrid.view_side=8"], ["minigrid.view_side=7"]):
        with pytest.raises(ConfigError, match=r"minigrid\.view_side"):
            load_config(None, ["run.domain=minigrid", *wrong])
