"""The entity detector on the real ROM, checked against RAM ground truth and the screen itself."""

from __future__ import annotations

import json
from importlib import resources

import cv2
import numpy as np
import pytest

from hdqn.common.config import MontezumaConfig
from hdqn.common.domains.montezuma.detector import (
    PLAY_ROWS,
    SKULL_RGB,
    DetectionError,
    box_centre,
    load_templates,
    room1_entities,
)
from hdqn.common.domains.montezuma.env import make_montezuma_env

# RAM ground truth (tests only): byte 3 room, 42/43 player x/y.
RAM_ROOM, RAM_X, RAM_Y = 3, 42, 43

# DESIGN.md's measured first-frame centres, (row, col). The key is the exception: DESIGN.md
# gives (103, 12), but the key's pixels span rows 99-113 and columns 13-19 of the first frame
# (column 12 is black), so its centre is (106, 16); `test_boxes_enclose_the_entity_pixels`
# checks that against the raw screen.
EXPECTED_CENTRES = {
    "left_door": (70, 21), "right_door": (70, 137), "middle_ladder": (114, 80),
    "bottom_left_ladder": (157, 24), "bottom_right_ladder": (157, 136), "key": (106, 16),
}
YELLOW = (232, 204, 99)  # doors, key and rope


@pytest.fixture(scope="module")
def first_screen() -> np.ndarray:
    env = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        env.reset()
        return env.render()
    finally:
        env.close()


def _ram_centre(ram: np.ndarray) -> tuple[float, float]:
    return 314.0 - float(ram[RAM_Y]), float(ram[RAM_X]) + 4.0


def _random_play_errors(cfg: MontezumaConfig, seed: int, hold: int, frames_wanted: int,
                        lagged: bool) -> tuple[np.ndarray, int, int]:
    """Detector-vs-RAM distances over visible room-1 frames of random play (each action held
    for `hold` steps); `lagged` compares with the RAM of the step before, the one the screen was
    drawn from. Also returns the room-1 frame count and the stale (not visible) frame count."""
    env = make_montezuma_env(cfg, seed=seed)
    rng = np.random.default_rng(seed)
    errors, stale_frames, frames, action = [], 0, 0, 0
    try:
        _, info = env.reset()
        last_visible, previous_ram = info["agent"], env.ale.getRAM().copy()
        for step in range(3 * frames_wanted):
            if step % hold == 0:
                action = int(rng.integers(18))
            _, _, terminated, truncated, info = env.step(action)
            ram = env.ale.getRAM().copy()
            truth = previous_ram if lagged else ram
            if ram[RAM_ROOM] == 1 and truth[RAM_ROOM] == 1:
                frames += 1
                if info["agent_visible"]:
                    row, col = info["agent"]
                    ram_row, ram_col = _ram_centre(truth)
                    errors.append(np.hypot(row - ram_row, col - ram_col))
                    last_visible = info["agent"]
                else:
                    stale_frames += 1
                    assert info["agent"] == last_visible, "a stale frame keeps the last position"
            previous_ram = ram
            if terminated or truncated:
                _, info = env.reset()
                last_visible, previous_ram = info["agent"], env.ale.getRAM().copy()
            if len(errors) >= frames_wanted:
                break
    finally:
        env.close()
    return np.array(errors), frames, stale_frames


def test_agent_centre_follows_ram_frame_by_frame() -> None:
    """One ALE frame a step, actions held 4 frames as with frameskip 4: the screen of a frame
    draws the positions the RAM held before that frame, and the detector matches them."""
    cfg = MontezumaConfig(end_on_life_loss=False, frameskip=1)
    errors, frames, stale = _random_play_errors(cfg, seed=3, hold=4, frames_wanted=2000,
                                                lagged=True)
    assert len(errors) >= 2000, f"only {len(errors)} visible frames in room 1"
    assert stale > 0, "random play should die at least once (the agent is not drawn then)"
    assert len(errors) / frames > 0.7, "the agent is visible in most frames"
    assert errors.mean() < 3.0, f"mean error {errors.mean():.2f} px"
    assert errors.max() <= 8.0, f"worst visible frame {errors.max():.2f} px"


def test_agent_centre_follows_ram_at_frameskip_4() -> None:
    """The actors' setting. The RAM read after a step is one frame ahead of the screen, which
    shows when the position jumps in that frame (stepping onto a ladder): rare, and bounded."""
    errors, _, _ = _random_play_errors(MontezumaConfig(end_on_life_loss=False), seed=3, hold=1,
                                       frames_wanted=2000, lagged=False)
    assert len(errors) >= 2000, f"only {len(errors)} visible frames in room 1"
    assert errors.mean() < 3.0, f"mean error {errors.mean():.2f} px"
    assert np.mean(errors > 8.0) < 0.005, f"{np.sum(errors > 8.0)} frames over 8 px"
    assert errors.max() < 12.0, f"worst visible frame {errors.max():.2f} px"


def test_static_entities_on_the_first_frame(first_screen: np.ndarray) -> None:
    entities = room1_entities(first_screen)
    assert set(entities) == {*EXPECTED_CENTRES, "rope"}
    for name, (row, col) in EXPECTED_CENTRES.items():
        found_row, found_col = box_centre(entities[name])
        assert np.hypot(found_row - row, found_col - col) <= 3.0, (name, entities[name])


def test_boxes_enclose_the_entity_pixels(first_screen: np.ndarray) -> None:
    """Each yellow entity's box is exactly the bounding box of its yellow pixels."""
    entities = room1_entities(first_screen)
    yellow = np.all(first_screen == YELLOW, axis=-1)
    for name in ("left_door", "right_door", "key", "rope"):
        top, left, bottom, right = entities[name]
        margin = np.zeros_like(yellow)
        margin[top - 3:bottom + 3, left - 3:right + 3] = True
        rows, cols = np.nonzero(yellow & margin)
        assert (rows.min(), cols.min(), rows.max() + 1, cols.max() + 1) == entities[name], name


def test_shipped_templates_are_cut_from_the_first_frame(first_screen: np.ndarray) -> None:
    assets = resources.files("hdqn.common.domains.montezuma").joinpath("assets")
    with assets.joinpath("templates.json").open() as handle:
        index = json.load(handle)
    templates = load_templates()
    assert set(templates) == set(index["templates"]) == {"door", "ladder", "key", "rope"}
    for kind, template in templates.items():
        top, left, bottom, right = template.cut_from
        assert np.array_equal(template.image, first_screen[top:bottom, left:right]), kind


def test_template_matching_rejects_other_screens(first_screen: np.ndarray) -> None:
    black = np.zeros_like(first_screen)
    with pytest.raises(DetectionError, match="room 1 shows 2 door"):
        room1_entities(black)
    with pytest.raises(DetectionError, match="RGB screen"):
        room1_entities(cv2.cvtColor(first_screen, cv2.COLOR_RGB2GRAY))


def test_skull_is_tracked_along_the_floor() -> None:
    env = make_montezuma_env(MontezumaConfig(), seed=0)
    try:
        _, info = env.reset()
        positions = [info["skull"]]
        for _ in range(40):
            _, _, _, _, info = env.step(0)
            positions.append(info["skull"])
            screen = env.render()
            rows, cols = np.nonzero(np.all(screen[PLAY_ROWS[0]:PLAY_ROWS[1]] == SKULL_RGB, -1))
            assert info["skull"] == pytest.approx((rows.mean() + PLAY_ROWS[0], cols.mean()))
    finally:
        env.close()
    rows = np.array([p[0] for p in positions])
    cols = np.array([p[1] for p in positions])
    assert np.all((rows > 160) & (rows < 180)), "the skull rolls on the bottom floor"
    assert np.ptp(cols) >= 10, "the skull moves"
    assert np.abs(np.diff(cols)).max() <= 3, "one step moves it a little"
