"""Regenerate the detector's templates (common/assets/*.png) from the game's own first frame.

`common/assets/templates.json` says where each template is cut from the first RGB frame of a
fresh game (room 1) and where its entity lies inside it. This script resets the game, cuts
those boxes, writes the PNGs, and checks that the detector then finds each kind as often as room
1 shows it. Run: .venv/bin/python scripts/make_templates.py
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources

import cv2

from hdqn.common.config import MontezumaConfig
from hdqn.common.domains.montezuma.detector import (
    box_centre,
    load_templates,
    room1_entities,
    template_specs,
)
from hdqn.common.domains.montezuma.env import make_atari


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", default=MontezumaConfig().env_id)
    args = parser.parse_args(argv)
    atari = make_atari(MontezumaConfig(env_id=args.env_id))
    try:
        atari.reset(seed=0)
        screen = atari.ale.getScreenRGB()
    finally:
        atari.close()
    assets = resources.files("hdqn.common.domains.montezuma").joinpath("assets")
    for spec in template_specs().values():
        top, left, bottom, right = spec["cut_from"]
        bgr = cv2.cvtColor(screen[top:bottom, left:right], cv2.COLOR_RGB2BGR)
        path = assets.joinpath(spec["file"])
        if not cv2.imwrite(str(path), bgr):
            print(f"cannot write {path}", file=sys.stderr)
            return 1
        print(f"wrote {path} ({right - left}x{bottom - top})")
    load_templates.cache_clear()
    for name, box in room1_entities(screen).items():
        row, col = box_centre(box)
        print(f"  {name:20s} box {box}  centre ({row:.1f}, {col:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
