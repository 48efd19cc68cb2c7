"""Montezuma's Revenge as the agent sees it: the environment, the critic and the goal masks,
on the real ROM. Scripted routes are fixed action sequences (sticky actions off, so the game
is deterministic), found once with a search over emulator states."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch

from hdqn.common.algo.loop import Assessment
from hdqn.common.config import Config, MontezumaConfig
from hdqn.common.domains import make_domain
from hdqn.common.domains.montezuma.critic import InternalCritic
from hdqn.common.domains.montezuma.detector import ROPE, SCREEN_SHAPE
from hdqn.common.domains.montezuma.env import N_ACTIONS, make_montezuma_env, preprocess
from hdqn.common.domains.montezuma.goals import (
    GOAL_NAMES,
    GoalSet,
    goal_mask_array,
    goal_set,
)

NOOP, UP, RIGHT, LEFT, DOWN, RIGHTFIRE, LEFTFIRE = 0, 2, 3, 4, 5, 11, 12
RAM_INVENTORY = 65


def expand(legs: tuple[tuple[int, int], ...]) -> list[int]:
    return [action for action, repeat in legs for _ in range(repeat)]


WALK_TO_MIDDLE_LADDER = expand(((DOWN, 8),))
WALK_OFF_THE_LEDGE = expand(((LEFT, 9),))  # left off the start platform: the fall kills
KEY_ROUTE = (
    (DOWN, 8),  # down the middle ladder
    (RIGHT, 12), (RIGHTFIRE, 1), (NOOP, 1),  # jump onto the rope
    (DOWN, 6), (RIGHTFIRE, 1), (NOOP, 3), (RIGHT, 2),  # down it, jump to the right ledge
    (DOWN, 8),  # down the bottom-right ladder
    (RIGHT, 1), (LEFT, 12), (LEFTFIRE, 1), (NOOP, 4), (LEFT, 11),  # left, over the skull
    (UP, 9),  # up the bottom-left ladder
    (LEFTFIRE, 1), (NOOP, 1),  # jump: the key is taken as the jump rises
)
DOOR_ROUTE = (
    *KEY_ROUTE,
    (NOOP, 4), (RIGHT, 3), (DOWN, 8),  # back down the bottom-left ladder
    (RIGHT, 13), (RIGHTFIRE, 1), (NOOP, 4), (RIGHT, 10),  # right, over the skull
    (UP, 9),  # up the bottom-right ladder
    (LEFT, 3), (LEFTFIRE, 1), (NOOP, 2), (DOWN, 6),  # onto the rope
    (LEFTFIRE, 1), (NOOP, 3), (LEFT, 3),  # jump to the middle ledge
    (UP, 10),  # up the middle ladder
    (LEFT, 3), (LEFTFIRE, 1), (NOOP, 4), (LEFT, 6), (NOOP, 1),  # over the gap, to the door
    (LEFT, 5),  # through the open left door, out of the room
)


@pytest.fixture(scope="module")
def goals() -> GoalSet:
    return goal_set(MontezumaConfig())


def _play(cfg: MontezumaConfig, actions: list[int], goals: GoalSet):
    """Steps with a critic judging every goal at each step; stops at the episode's end."""
    env = make_montezuma_env(cfg, seed=0)
    critic = InternalCritic(goals, cfg)
    steps = []
    try:
        _, info = env.reset()
        critic.reset(info)
        for action in actions:
            _, reward, terminated, truncated, info = env.step(action)
            verdicts = [critic.assess(goal, info, terminated) for goal in range(len(goals))]
            steps.append((reward, terminated, truncated, info, verdicts))
            if terminated or truncated:
                break
    finally:
        env.close()
    return steps


def test_spaces_and_first_observation() -> None:
    env = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        assert env.action_space.n == N_ACTIONS == 18
        assert env.observation_space.shape == (4, 84, 84)
        obs, info = env.reset()
        assert obs.dtype == np.uint8 and obs.shape == (4, 84, 84)
        first = preprocess(env.ale.getScreenGrayscale())
        assert np.array_equal(first, cv2.resize(env.ale.getScreenGrayscale(), (84, 84),
                                                interpolation=cv2.INTER_AREA))
        assert all(np.array_equal(frame, first) for frame in obs), "the first frame, 4 times"
        assert info["room"] == 1 and info["lives"] == 6 and info["agent_visible"]
        assert not info["life_lost"] and not info["left_room"] and info["events"] == ()
        assert np.hypot(info["agent"][0] - 79, info["agent"][1] - 80) < 3
        assert info["skull"] is not None
        assert env.render().shape == (*SCREEN_SHAPE, 3)
    finally:
        env.close()


def test_stack_shifts_with_the_newest_frame_last() -> None:
    env = make_montezuma_env(MontezumaConfig(frame_stack=3), seed=0)
    try:
        previous, _ = env.reset()
        assert previous.shape == (3, 84, 84)
        for action in (RIGHT,) * 6:
            obs, reward, terminated, truncated, info = env.step(action)
            assert np.array_equal(obs[:-1], previous[1:])
            assert np.array_equal(obs[-1], preprocess(env.ale.getScreenGrayscale()))
            assert (reward, terminated, truncated) == (0.0, False, False)
            assert {"agent", "agent_visible", "room", "life_lost", "left_room", "events",
                    "skull"} <= set(info)
            previous = obs
        assert not np.array_equal(obs[0], obs[-1]), "the agent moved"
    finally:
        env.close()


def test_walking_to_the_middle_ladder_fires_that_goal_and_no_other(goals: GoalSet) -> None:
    cfg = MontezumaConfig()
    steps = _play(cfg, WALK_TO_MIDDLE_LADDER, goals)
    ladder = goals.index("middle_ladder")
    reached = {goals.names[g] for *_, verdicts in steps for g, v in enumerate(verdicts)
               if v.reached}
    assert reached == {"middle_ladder"}
    fired = [i for i, (*_, verdicts) in enumerate(steps) if verdicts[ladder].reached]
    assert fired and fired[0] > 0, "not reached at the start, reached on the way down"
    assert steps[fired[0]][4][ladder] == Assessment(cfg.goal_reward, True,
                                                    ("goal:middle_ladder",))
    assert all(v == Assessment(0.0, False, ()) for *_, verdicts in steps
               for g, v in enumerate(verdicts) if g != ladder)


def test_goal_radius_is_configurable(goals: GoalSet) -> None:
    ladder = goals.index("middle_ladder")

    def first_reached(radius: float) -> int | None:
        steps = _play(MontezumaConfig(goal_radius_px=radius), WALK_TO_MIDDLE_LADDER, goals)
        return next((i for i, (*_, v) in enumerate(steps) if v[ladder].reached), None)

    assert first_reached(30.0) < first_reached(9.0)
    assert first_reached(0.5) is None


def test_losing_a_life_is_terminal(goals: GoalSet) -> None:
    cfg = MontezumaConfig(death_penalty=-2.0, step_cost=0.1)
    steps = _play(cfg, WALK_OFF_THE_LEDGE, goals)
    reward, terminated, truncated, info, verdicts = steps[-1]
    assert len(steps) == len(WALK_OFF_THE_LEDGE), "the life is lost on the last step"
    assert reward == 0.0
    assert terminated and not truncated and info["life_lost"]
    assert info["events"] == ("death",) and info["lives"] == 5
    assert all(v == Assessment(-2.0, False, ("death",)) for v in verdicts)
    assert not any(t for _, t, *_ in steps[:-1])
    # a step cost (the authors' shaping) on every step that neither reaches nor dies
    assert all(v.intrinsic == -0.1 for *_, verdicts in steps[:-1] for v in verdicts
               if not v.reached)


def test_a_finished_episode_needs_a_reset() -> None:
    env = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        env.reset()
        for action in WALK_OFF_THE_LEDGE:
            terminated = env.step(action)[2]
        assert terminated
        with pytest.raises(RuntimeError, match="reset"):
            env.step(NOOP)
        _, info = env.reset()
        assert info["lives"] == 6 and info["room"] == 1
    finally:
        env.close()


def test_without_end_on_life_loss_the_game_goes_on(goals: GoalSet) -> None:
    steps = _play(MontezumaConfig(end_on_life_loss=False), WALK_OFF_THE_LEDGE + [NOOP] * 20,
                  goals)
    assert len(steps) == len(WALK_OFF_THE_LEDGE) + 20 and not any(s[1] for s in steps)
    died = len(WALK_OFF_THE_LEDGE) - 1
    assert steps[died][3]["life_lost"] and steps[died][3]["lives"] == 5
    stale = [info for *_, info, _ in steps[died + 1:] if not info["agent_visible"]]
    assert stale, "the agent is not drawn while it dies"
    assert all(info["agent"] == stale[0]["agent"] for info in stale)
    assert not any(v.reached for *_, info, verdicts in steps if not info["agent_visible"]
                   for v in verdicts)


def test_episode_cap_truncates() -> None:
    env = make_montezuma_env(MontezumaConfig(max_episode_steps=5), seed=0)
    try:
        env.reset()
        results = [env.step(NOOP)[2:4] for _ in range(5)]
    finally:
        env.close()
    assert results == [(False, False)] * 4 + [(False, True)]


def test_key_door_and_room_exit_on_a_scripted_route(goals: GoalSet) -> None:
    cfg = MontezumaConfig()
    route = expand(DOOR_ROUTE)
    steps = _play(cfg, route, goals)
    assert len(steps) == len(route), "the route ends the episode on its last step"
    events = {}
    for i, (_, _, _, info, _) in enumerate(steps):
        for event in info["events"]:
            events.setdefault(event, []).append(i)
    key_step, door_step = events["key"][0], events["door"][0]
    assert events == {"key": [key_step], "door": [door_step], "left_room": [len(route) - 1]}
    rewards = {i: s[0] for i, s in enumerate(steps) if s[0]}
    assert rewards == {key_step: 100.0, door_step: 300.0}, "extrinsic rewards are not clipped"
    assert key_step == len(expand(KEY_ROUTE)) - 1 and key_step < door_step
    key = goals.index("key")
    assert steps[key_step][4][key] == Assessment(cfg.goal_reward, True, ("key", "goal:key"))
    left_door = goals.index("left_door")
    door_reached = [i for i, s in enumerate(steps) if s[4][left_door].reached]
    assert door_reached and door_step <= door_reached[0] <= door_step + 1
    _, terminated, truncated, info, _ = steps[-1]
    assert terminated and not truncated and info["left_room"] and info["room"] != 1


def test_reset_gives_a_fresh_game() -> None:
    """Reset restores the state ALE's game reset reaches; play from it matches a new game."""
    rng = np.random.default_rng(7)
    actions = [int(a) for a in rng.integers(0, N_ACTIONS, 60)]
    played = make_montezuma_env(MontezumaConfig(), seed=0)
    fresh = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        played.reset()
        for action in expand(KEY_ROUTE):
            played.step(action)
        assert played.ale.getRAM()[RAM_INVENTORY] != 0, "the key is held"
        obs_played, info_played = played.reset()
        obs_fresh, info_fresh = fresh.reset()
        assert np.array_equal(obs_played, obs_fresh) and info_played == info_fresh
        assert np.array_equal(played.render(), fresh.render())
        assert played.entities == fresh.entities
        for action in actions:
            a, b = played.step(action), fresh.step(action)
            assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
            if a[2] or a[3]:
                break
    finally:
        played.close()
        fresh.close()


def test_sticky_actions_follow_the_seed() -> None:
    cfg = MontezumaConfig(repeat_action_probability=0.25, end_on_life_loss=False)
    actions = [int(a) for a in np.random.default_rng(1).integers(0, N_ACTIONS, 150)]

    def trajectory(seed: int) -> list[tuple[int, ...]]:
        env = make_montezuma_env(cfg, seed=seed)
        try:
            env.reset()
            return [tuple(env.step(action)[4]["agent"]) for action in actions]
        finally:
            env.close()

    assert trajectory(5) == trajectory(5)
    assert trajectory(5) != trajectory(6)


@pytest.mark.parametrize("action", [N_ACTIONS, -1, 1.0, True, "3"])
def test_bad_actions_are_refused(action) -> None:
    env = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        env.reset()
        with pytest.raises(ValueError, match=r"action must be an integer in \[0, 18\)"):
            env.step(action)
    finally:
        env.close()


def test_goal_set_order_and_rebuild(goals: GoalSet) -> None:
    assert goals.names == GOAL_NAMES == ("left_door", "right_door", "middle_ladder",
                                         "bottom_left_ladder", "bottom_right_ladder", "key")
    assert len(goals) == 6 and goals.boxes.shape == (6, 4) and goals.centres.shape == (6, 2)
    env = make_montezuma_env(MontezumaConfig(), seed=11)
    try:
        env.reset()
        assert GoalSet.from_entities(env.entities) == goals
    finally:
        env.close()
    with_rope = goal_set(MontezumaConfig(include_rope=True))
    assert with_rope.names == (*GOAL_NAMES, ROPE) and len(with_rope) == 7
    assert with_rope.entity_boxes[:6] == goals.entity_boxes
    with pytest.raises(KeyError, match="no goal named 'torch'"):
        goals.index("torch")


def test_goal_masks_cover_their_box_and_nothing_else(goals: GoalSet) -> None:
    masks = goal_mask_array(goals)
    cell_h, cell_w = SCREEN_SHAPE[0] / 84, SCREEN_SHAPE[1] / 84
    rows = np.arange(84)
    for goal, (top, left, bottom, right) in enumerate(goals.entity_boxes):
        mask = masks[goal]
        assert mask.dtype == np.uint8 and mask.shape == (84, 84) and set(np.unique(mask)) == {0, 1}
        # A cell is set exactly when its stretch of the full screen overlaps the box.
        row_hits = (rows * cell_h < bottom) & ((rows + 1) * cell_h > top)
        col_hits = (rows * cell_w < right) & ((rows + 1) * cell_w > left)
        assert np.array_equal(mask, np.outer(row_hits, col_hits).astype(np.uint8)), goal
        # Drawn back onto the full screen, the mask covers every pixel of the box.
        full = cv2.resize(mask, SCREEN_SHAPE[::-1], interpolation=cv2.INTER_NEAREST)
        assert full[top:bottom, left:right].all()
    assert not masks.flags.writeable, "the masks are shared"
    domain = make_domain(Config())
    ids = torch.tensor([5, 0, 2, 2, 4])
    batch = domain.goal_masks(torch.zeros(5, 4, 84, 84, dtype=torch.uint8), ids)
    assert batch.shape == (5, 84, 84) and batch.dtype == torch.uint8
    assert np.array_equal(batch.numpy(), masks[ids.numpy()])


def test_critic_ignores_a_stale_position_and_checks_its_input(goals: GoalSet) -> None:
    cfg = MontezumaConfig()
    critic = InternalCritic(goals, cfg)
    env = make_montezuma_env(cfg, seed=0)
    try:
        _, info = env.reset()
    finally:
        env.close()
    critic.reset(info)
    key = goals.index("key")
    at_key = dict(info, agent=tuple(goals.centres[key]))
    assert critic.assess(key, at_key, False) == Assessment(1.0, True, ("goal:key",))
    assert critic.assess(key, dict(at_key, agent_visible=False), False).reached is False
    with pytest.raises(KeyError, match="agent_visible"):
        critic.reset({"agent": (0.0, 0.0), "life_lost": False, "events": ()})


def test_a_goal_the_agent_already_stands_at_cannot_be_chosen(goals: GoalSet) -> None:
    """The authors' code forbade re-picking the goal just reached: otherwise the option ends
    after one step of no effort and counts as a success for epsilon1."""
    cfg = MontezumaConfig()
    critic = InternalCritic(goals, cfg)
    env = make_montezuma_env(cfg, seed=0)
    try:
        _, info = env.reset()
        assert critic.available(info).all()  # the start is near no entity
        ladder = goals.index("middle_ladder")
        for action in WALK_TO_MIDDLE_LADDER:
            _, _, _, _, info = env.step(action)
            if critic.assess(ladder, info, False).reached:
                break
        else:
            raise AssertionError("the walk never reached the middle ladder")
    finally:
        env.close()
    allowed = critic.available(info)
    assert not allowed[ladder] and allowed.sum() == len(goals) - 1
    assert critic.available(dict(info, agent_visible=False)).all()


def test_entities_command_draws_and_lists_the_goals(tmp_path) -> None:
    out = tmp_path / "pictures" / "entities.png"
    result = subprocess.run([sys.executable, "-m", "hdqn.common.cli", "entities", "--out",
                             str(out)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for goal, name in enumerate(GOAL_NAMES):
        assert f"{goal}  {name}" in result.stdout
    assert "rope" in result.stdout and "agent" in result.stdout and "skull" in result.stdout
    assert "(113.5,  79.5)" in result.stdout, "the middle ladder's centre"
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (630, 480, 3)


def test_entities_command_reports_an_unwritable_path(tmp_path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = subprocess.run([sys.executable, "-m", "hdqn.common.cli", "entities", "--out",
                             str(blocker / "x.png")], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    [line] = [line for line in result.stderr.splitlines() if line.startswith("hdqn")]
    assert line == (f"hdqn entities: cannot write {blocker / 'x.png'}: cannot make the folder "
                    f"{blocker} (File exists)"), line
