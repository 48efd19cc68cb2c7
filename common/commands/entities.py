"""`hdqn entities`: what the goals are, drawn on the first frame of room 1 and listed.

Writes a PNG of the screen (upscaled so the names are readable) with each detected entity's
box, name and centre, ringed by the internal critic's goal radius, and the agent's and the
skull's boxes and centres, and prints the table of centres.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.domains.montezuma.detector import (
    ROPE,
    Box,
    DetectionError,
    agent_box,
    box_centre,
    skull_box,
)
from hdqn.common.domains.montezuma.env import make_montezuma_env
from hdqn.common.domains.montezuma.goals import GoalSet
from hdqn.common.failures import no_space, out_of_space

# BGR colours of the drawing, by what is drawn.
_GOAL_COLOUR = (0, 215, 255)
_OTHER_COLOUR = (200, 200, 200)
_AGENT_COLOUR = (80, 80, 255)
_SKULL_COLOUR = (255, 255, 0)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    parser.add_argument("--out", default="entities.png", metavar="PATH",
                        help="where to write the PNG (default: entities.png)")
    parser.add_argument("--scale", type=int, default=3, help="upscaling of the 210x160 screen")


def _draw_box(image: np.ndarray, box: Box, label: str, colour: tuple[int, int, int],
              scale: int, centre: tuple[float, float], radius: float = 0.0) -> None:
    """The box, its label, and a dot at `centre` (ringed by the critic's radius for goals)."""
    top, left, bottom, right = (v * scale for v in box)
    cv2.rectangle(image, (left, top), (right - 1, bottom - 1), colour, 2)
    dot = (round((centre[1] + 0.5) * scale), round((centre[0] + 0.5) * scale))
    cv2.circle(image, dot, 3, colour, -1)
    if radius > 0:
        cv2.circle(image, dot, round(radius * scale), colour, 1, cv2.LINE_AA)
    (width, height), baseline = cv2.getTextSize(label, _FONT, 0.45, 1)
    x = min(max(left, 0), image.shape[1] - width - 2)
    y = top - 4 if top - height - 6 >= 0 else bottom + height + 4
    cv2.rectangle(image, (x - 1, y - height - 2), (x + width + 1, y + baseline), (0, 0, 0), -1)
    cv2.putText(image, label, (x, y), _FONT, 0.45, colour, 1, cv2.LINE_AA)


def _format_point(point: tuple[float, float]) -> str:
    return f"({point[0]:5.1f}, {point[1]:5.1f})"


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    if args.scale < 1 or args.scale > 10:
        print(f"hdqn entities: --scale must be in [1, 10], got {args.scale}", file=sys.stderr)
        return 2
    env = make_montezuma_env(cfg.montezuma, seed=cfg.run.seed)
    try:
        _, info = env.reset()
        screen = env.render()
        entities = env.entities
    except DetectionError as error:
        print(f"hdqn entities: {error}", file=sys.stderr)
        return 1
    finally:
        env.close()
    goals = GoalSet.from_entities(entities, include_rope=cfg.montezuma.include_rope)
    scale = args.scale
    image = cv2.resize(cv2.cvtColor(screen, cv2.COLOR_RGB2BGR), None, fx=scale, fy=scale,
                       interpolation=cv2.INTER_NEAREST)
    print(f"{'goal':>4}  {'entity':20s} {'centre (row, col)':18s} box (top, left, bottom, right)")
    for name, box in entities.items():
        goal = goals.index(name) if name in goals.names else None
        label = f"{goal} {name}" if goal is not None else f"{name} (not a goal)"
        _draw_box(image, box, label, _GOAL_COLOUR if goal is not None else _OTHER_COLOUR, scale,
                  box_centre(box), cfg.montezuma.goal_radius_px if goal is not None else 0.0)
        print(f"{'-' if goal is None else goal:>4}  {name:20s} {_format_point(box_centre(box)):18s}"
              f" {box}")
    sprites = (("agent", agent_box(screen), _AGENT_COLOUR, info["agent"]),
               ("skull", skull_box(screen), _SKULL_COLOUR, info["skull"]))
    for name, box, colour, centre in sprites:
        if box is None or centre is None:
            print(f"{'':>4}  {name:20s} not visible")
            continue
        _draw_box(image, box, name, colour, scale, centre)
        print(f"{'':>4}  {name:20s} {_format_point(centre):18s} {box}")
    if not cfg.montezuma.include_rope:
        print(f"({ROPE} is a goal only with --set montezuma.include_rope=true)")
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"hdqn entities: cannot write {out}: cannot make the folder {out.parent} "
              f"({error.strerror})", file=sys.stderr)
        return 2
    try:
        written, why = cv2.imwrite(str(out), image), "an image path (.png) in a writable folder?"
    except cv2.error as error:  # e.g. a suffix OpenCV has no writer for
        written, why = False, str(error).strip().splitlines()[-1]
    if not written and out_of_space(out.parent):
        raise no_space(str(out))
    if not written:
        print(f"hdqn entities: cannot write {out}: {why}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({image.shape[1]}x{image.shape[0]})")
    return 0
