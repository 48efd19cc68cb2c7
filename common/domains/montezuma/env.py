"""Montezuma's Revenge as the h-DQN agent sees it: 84x84 grayscale stacks and entity events.

The game runs in ALE through gymnasium and ale-py (frameskip 4, sticky actions off by default,
all 18 actions). Each step yields the newest 84x84 frame (OpenCV's area resize of ALE's own
grayscale screen) pushed onto a stack, newest last; a reset fills the stack with the first frame,
as the replay server does when it rebuilds an episode's first stacks. The detector finds the
agent, the skull, and the key and doors that vanish when collected or opened. The screen is read
as ALE's palette indices and turned into grayscale and RGB values with the tables of a `Palette`
learnt from ALE's own conversions: the same pixels, at a fraction of the cost.

Episodes end, for learning, when a life is lost (the next reset starts a fresh game, so every
episode begins in a fresh room 1), when the game is over, when the agent leaves the first room
(the goals belong to it) and at `max_episode_steps`. The extrinsic reward is not clipped.
The room byte of the RAM and ALE's lives counter serve only these episode rules.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any, ClassVar

import ale_py
import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hdqn.common.config import MontezumaConfig
from hdqn.common.domains import FirstResetSeed
from hdqn.common.domains.montezuma.detector import (
    SCREEN_SHAPE,
    SKULL_RGB,
    AgentDetector,
    AgentSighting,
    Box,
    ColourTracker,
    Palette,
    load_templates,
    room1_entities,
)

FRAME_SIZE = 84
N_ACTIONS = 18
RAM_ROOM = 3

gym.register_envs(ale_py)


def make_atari(cfg: MontezumaConfig) -> Any:
    """The bare ALE environment (gymnasium's AtariEnv, no wrappers), grayscale observations."""
    try:
        env = gym.make(cfg.env_id, obs_type="grayscale", frameskip=cfg.frameskip,
                       repeat_action_probability=cfg.repeat_action_probability,
                       full_action_space=True)
    except gym.error.Error as error:
        raise ValueError(f"montezuma.env_id {cfg.env_id!r}: not an ALE environment "
                         f"gymnasium can make ({error})") from None
    atari = env.unwrapped
    if not hasattr(atari, "ale"):
        env.close()
        raise ValueError(f"montezuma.env_id {cfg.env_id!r} is not an ALE environment")
    return atari


def preprocess(gray: np.ndarray) -> np.ndarray:
    """ALE's 210x160 grayscale screen -> 84x84 uint8 (area averaging, as DQN does)."""
    return cv2.resize(gray, (FRAME_SIZE, FRAME_SIZE), interpolation=cv2.INTER_AREA)


# 210 screen rows make 84 frame rows, 5 : 2: screen rows [5k, 5k + 5) make frame rows
# [2k, 2k + 2) and nothing else.
BAND_SCREEN_ROWS, BAND_FRAME_ROWS = 5, 2
N_BANDS = SCREEN_SHAPE[0] // BAND_SCREEN_ROWS


def _already_gray(rows: np.ndarray) -> np.ndarray:
    return rows


class FramePreprocessor:
    """`preprocess` over consecutive screens of one game, redoing only the bands that changed.

    OpenCV's area resize of a 5-row band (full width, the same 5 : 2 row scale) gives exactly
    that band's two frame rows of the whole-screen resize, so a frame is the previous frame
    with its changed bands resized again. Montezuma's Revenge redraws about a fifth of its
    bands a step (the agent, the skull), so this costs about a fifth of `preprocess`.
    Screens are grayscale, or anything `to_gray` turns into grayscale rows (the environment
    hands over palette indices, and converts only the changed rows).
    """

    def __init__(self, to_gray: Callable[[np.ndarray], np.ndarray] = _already_gray) -> None:
        self.to_gray = to_gray
        self._screen = np.zeros(SCREEN_SHAPE, np.uint8)
        self._screen_words = self._screen.reshape(N_BANDS, -1).view(np.uint64)
        self._frame = np.zeros((FRAME_SIZE, FRAME_SIZE), np.uint8)

    def reset(self, screen: np.ndarray) -> np.ndarray:
        """A screen with no predecessor; returns its frame (a view: copy to keep it)."""
        if screen.dtype != np.uint8 or screen.shape != SCREEN_SHAPE:
            raise ValueError(f"expected a screen uint8 {SCREEN_SHAPE}, got {screen.dtype} "
                             f"{screen.shape}")
        self._screen[:] = screen
        self._frame[:] = preprocess(self.to_gray(screen))
        return self._frame

    def update(self, screen: np.ndarray) -> np.ndarray:
        """The next screen of the same game; returns its frame (a view: copy to keep it)."""
        words = screen.reshape(N_BANDS, -1).view(np.uint64)
        changed = (words != self._screen_words).any(axis=1).nonzero()[0].tolist()
        # Runs of adjacent bands (band - position is constant along one), one resize each.
        for _, run in itertools.groupby(enumerate(changed), lambda item: item[1] - item[0]):
            bands = [band for _, band in run]
            rows = slice(bands[0] * BAND_SCREEN_ROWS, (bands[-1] + 1) * BAND_SCREEN_ROWS)
            self._frame[bands[0] * BAND_FRAME_ROWS:(bands[-1] + 1) * BAND_FRAME_ROWS] = (
                cv2.resize(self.to_gray(screen[rows]),
                           (FRAME_SIZE, len(bands) * BAND_FRAME_ROWS),
                           interpolation=cv2.INTER_AREA))
            self._screen[rows] = screen[rows]
        return self._frame


class MontezumaEnv(gym.Env):
    """gymnasium API; observations uint8 (frame_stack, 84, 84), newest frame last.

    `info` of every reset and step holds: agent (row, col) full-screen centre, last known when
    not visible; agent_visible; skull (row, col) or None; room; lives; life_lost; left_room;
    events, a tuple among "key", "door", "death", "left_room" for this step; episode_step.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, cfg: MontezumaConfig, seed: int | None = None) -> None:
        self.cfg = cfg
        self.render_mode = "rgb_array"
        self._atari = make_atari(cfg)
        self.ale = self._atari.ale
        if self._atari.action_space.n != N_ACTIONS:
            raise ValueError(f"{cfg.env_id}: expected the full {N_ACTIONS}-action set, got "
                             f"{self._atari.action_space.n}")
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.observation_space = spaces.Box(0, 255, (cfg.frame_stack, FRAME_SIZE, FRAME_SIZE),
                                            np.uint8)
        self._actions = self.ale.getLegalActionSet()
        self._first_seed = FirstResetSeed(seed)
        self._indices = np.zeros(SCREEN_SHAPE, np.uint8)  # the screen, as palette indices
        self._palette = Palette()
        self._stack = np.zeros(self.observation_space.shape, np.uint8)
        self._preprocessor = FramePreprocessor(self._gray_rows)
        self._agent = AgentDetector()
        self._skull = ColourTracker(SKULL_RGB)
        self._entities: dict[str, Box] = {}
        self._entities_indices: np.ndarray | None = None
        self._start_state: ale_py.ALEState | None = None
        self._start_indices = self._indices.copy()
        self._present: dict[str, bool] = {}
        self._steps = 0
        self._lives = 0
        self._start_room = 0
        self._left_room = False
        self._over = True

    @property
    def entities(self) -> dict[str, Box]:
        """The named static entities of room 1, detected at the last reset."""
        return dict(self._entities)

    def render(self) -> np.ndarray:
        """The RGB screen of the last reset or step (a new array)."""
        return self._palette.to_rgb(self._indices)

    def close(self) -> None:
        self._atari.close()

    def _learn_screen(self) -> np.ndarray:
        """Teach the palette ALE's current screen, the one in `_indices`; returns its RGB."""
        gray, rgb = self.ale.getScreenGrayscale(), self.ale.getScreenRGB()
        if not np.array_equal(self.ale.getScreen(), self._indices):
            raise RuntimeError("palette: ALE's current screen is not the one being converted")
        self._palette.learn(self._indices, gray, rgb)
        return rgb

    def _gray_rows(self, rows: np.ndarray) -> np.ndarray:
        """Grayscale of rows of `_indices`, learning the palette first if they show new indices."""
        if not self._palette.knows(rows):
            self._learn_screen()
        return cv2.LUT(rows, self._palette.gray)

    def _detect_room(self, rgb: np.ndarray) -> None:
        # A fresh game always shows the same first frame; detect again only if it differs.
        if self._entities_indices is None or not np.array_equal(self._entities_indices,
                                                                 self._indices):
            self._entities = room1_entities(rgb, self.cfg.template_threshold)
            self._entities_indices = self._indices.copy()

    def _shows(self, name: str) -> bool:
        """Whether the entity still looks as it did on the first frame."""
        template = load_templates()["key" if name == "key" else "door"]
        top, left, bottom, right = self._entities[name]
        e_top, e_left, e_bottom, e_right = template.entity_box
        return np.array_equal(self._palette.to_rgb(self._indices[top:bottom, left:right]),
                              template.image[e_top:e_bottom, e_left:e_right])

    def _info(self, life_lost: bool, events: tuple[str, ...], room: int,
              sighting: AgentSighting) -> dict[str, Any]:
        skull = self._skull.locate(self._indices, self._palette)
        return {"agent": sighting.centre, "agent_visible": sighting.visible,
                "skull": skull, "room": room, "lives": self._lives, "life_lost": life_lost,
                "left_room": self._left_room, "events": events, "episode_step": self._steps}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        seed = self._first_seed.take(seed)
        super().reset(seed=seed)
        if seed is not None or self._start_state is None:
            self._atari.reset(seed=seed)
            self.ale.getScreen(self._indices)
            rgb = self._learn_screen()
            self._start_state = self.ale.cloneState()
            self._start_indices = self._indices.copy()
            self._detect_room(rgb)
        else:
            # The state ALE's game reset reaches, restored: the same game (and the same first
            # frame) for 0.05 ms instead of the 5 ms, 15 agent steps, a reset emulates. ALE
            # keeps showing the old screen until the next step, so the first one is kept here.
            self.ale.restoreState(self._start_state)
            self._indices[:] = self._start_indices
        self._present = {name: True for name in ("key", "left_door", "right_door")}
        self._stack[:] = self._preprocessor.reset(self._indices)
        sighting = self._agent.reset(self._indices, self._palette)
        self._skull.reset()
        self._steps = 0
        self._lives = self.ale.lives()
        self._start_room = int(self.ale.getRAM()[RAM_ROOM])
        self._left_room = False
        self._over = False
        return self._stack.copy(), self._info(False, (), self._start_room, sighting)

    def _collected(self) -> list[str]:
        """Events of a rewarded step: which of the key and doors vanished from the screen."""
        events = []
        for name in ("key", "left_door", "right_door"):
            if self._present[name] and not self._shows(name):
                self._present[name] = False
                events.append("key" if name == "key" else "door")
        return events

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._over:
            raise RuntimeError("the episode is over (or never began): call reset() first")
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or not (
                0 <= action < N_ACTIONS):
            raise ValueError(f"action must be an integer in [0, {N_ACTIONS}), got {action!r}")
        ale_action = self._actions[action]
        reward = 0
        for _ in range(self.cfg.frameskip):
            reward += self.ale.act(ale_action)
        self.ale.getScreen(self._indices)
        self._steps += 1
        self._stack[:-1] = self._stack[1:]
        # Converts the changed rows, so the palette then knows every index on the screen.
        self._stack[-1] = self._preprocessor.update(self._indices)
        sighting = self._agent.update(self._indices, self._palette)
        lives = self.ale.lives()
        life_lost = lives < self._lives
        self._lives = lives
        room = int(self.ale.getRAM()[RAM_ROOM])
        in_start_room = room == self._start_room
        events = self._collected() if reward > 0 and in_start_room else []
        if life_lost:
            events.append("death")
        if not in_start_room and not self._left_room:
            self._left_room = True
            events.append("left_room")
        terminated = bool(self.ale.game_over(with_truncation=False)
                          or (self.cfg.end_on_life_loss and life_lost)
                          or (self.cfg.end_on_room_exit and self._left_room))
        truncated = not terminated and bool(self.ale.game_truncated()
                                            or self._steps >= self.cfg.max_episode_steps)
        self._over = terminated or truncated
        info = self._info(life_lost, tuple(events), room, sighting)
        return self._stack.copy(), float(reward), terminated, truncated, info


def make_montezuma_env(cfg: MontezumaConfig, seed: int | None = None) -> MontezumaEnv:
    """The environment every actor runs; `seed` applies to its first reset."""
    return MontezumaEnv(cfg, seed)
