"""The goals of Montezuma's Revenge: the entities of the first room, and their masks.

The meta-controller's goal g is an index into a `GoalSet`: 0..5 are the six entities the
authors used (left door, right door, middle ladder, bottom-left ladder, bottom-right ladder,
key) and 6 is the rope when `montezuma.include_rope` is set. The controller sees g as a fifth
input channel, the 84x84 binary mask of the entity's box (`goal_mask_array`), looked up by goal
id wherever it is needed, so it is never stored or sent per transition.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from hdqn.common.config import MontezumaConfig
from hdqn.common.domains.montezuma.detector import (
    ROPE,
    SCREEN_SHAPE,
    Box,
    DetectionError,
    box_centre,
)
from hdqn.common.domains.montezuma.env import FRAME_SIZE, make_montezuma_env

GOAL_NAMES = ("left_door", "right_door", "middle_ladder", "bottom_left_ladder",
              "bottom_right_ladder", "key")


@dataclass(frozen=True)
class GoalSet:
    """The ordered goal entities: names and boxes in full-screen pixels (see `detector`)."""

    names: tuple[str, ...]
    entity_boxes: tuple[Box, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.entity_boxes) or not self.names:
            raise ValueError("a GoalSet needs one box per name, and at least one goal")
        for name, (top, left, bottom, right) in zip(self.names, self.entity_boxes, strict=True):
            if not (0 <= top < bottom <= SCREEN_SHAPE[0] and 0 <= left < right <= SCREEN_SHAPE[1]):
                raise ValueError(f"goal {name!r}: box {(top, left, bottom, right)} is not a "
                                 f"non-empty box inside the {SCREEN_SHAPE} screen")

    @classmethod
    def from_entities(cls, entities: Mapping[str, Box], include_rope: bool = False) -> GoalSet:
        names = GOAL_NAMES + ((ROPE,) if include_rope else ())
        missing = [name for name in names if name not in entities]
        if missing:
            raise DetectionError(f"entities missing for goals: {', '.join(missing)}")
        return cls(names, tuple(tuple(int(v) for v in entities[name]) for name in names))

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        if name not in self.names:
            raise KeyError(f"no goal named {name!r}; goals are {', '.join(self.names)}")
        return self.names.index(name)

    @functools.cached_property
    def boxes(self) -> np.ndarray:
        """(G, 4) int: top, left, bottom, right (exclusive) per goal."""
        boxes = np.array(self.entity_boxes, dtype=np.int64)
        boxes.setflags(write=False)
        return boxes

    @functools.cached_property
    def centres(self) -> np.ndarray:
        """(G, 2) float: (row, col) centre per goal."""
        centres = np.array([box_centre(box) for box in self.entity_boxes], dtype=np.float64)
        centres.setflags(write=False)
        return centres


@functools.lru_cache(maxsize=8)
def _detected_goal_set(env_id: str, include_rope: bool, threshold: float) -> GoalSet:
    env = make_montezuma_env(MontezumaConfig(env_id=env_id, template_threshold=threshold))
    try:
        env.reset()
        return GoalSet.from_entities(env.entities, include_rope)
    finally:
        env.close()


def goal_set(cfg: MontezumaConfig) -> GoalSet:
    """The goals, detected on the first frame of a fresh game (a few ms, once per process).

    Every process that needs the goals (actors, the learner rebuilding masks from goal ids)
    calls this and gets the same set: the first frame of room 1 never changes.
    """
    return _detected_goal_set(cfg.env_id, cfg.include_rope, cfg.template_threshold)


def _scaled_span(start: int, stop: int, extent: int, size: int) -> tuple[int, int]:
    """The cells of a `size`-cell axis that overlap pixels [start, stop) of an `extent` axis."""
    return start * size // extent, -(-stop * size // extent)


def goal_mask_array(goals: GoalSet, size: int = FRAME_SIZE) -> np.ndarray:
    """(G, size, size) uint8 0/1, read-only: per goal, the cells that overlap its box.

    A cell is 1 exactly when it overlaps the box, so the mask covers the whole box and nothing
    that does not touch it.
    """
    masks = np.zeros((len(goals), size, size), dtype=np.uint8)
    for goal, (top, left, bottom, right) in enumerate(goals.entity_boxes):
        r0, r1 = _scaled_span(top, bottom, SCREEN_SHAPE[0], size)
        c0, c1 = _scaled_span(left, right, SCREEN_SHAPE[1], size)
        masks[goal, r0:r1, c0:c1] = 1
    masks.setflags(write=False)
    return masks
