"""`hdqn eval CHECKPOINT`: play the trained networks and say how well they do.

The checkpoint describes itself (config and goal names), so nothing else is needed. The play
goes through the one hierarchical loop (`montezuma_loop`) with a fixed epsilon for both levels,
0.1 as in the paper's test run, 0 for greedy play. A table gives per episode and on average the
extrinsic return, the goals chosen and reached, and whether the key was taken and a door opened.
With `--video` every step's screen is written, upscaled, with the current goal's box in red and
the goal's name and the score in a strip below it (the paper's Figure 5), streamed to ffmpeg so
memory stays one frame whatever the length.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from hdqn.actors.policy import montezuma_loop
from hdqn.common.config import Config, ConfigError, check_consistency, from_dict, set_value
from hdqn.common.detector import SCREEN_SHAPE, DetectionError
from hdqn.common.goals import GoalSet, goal_set
from hdqn.common.hierarchy import (
    AnnealedGoalEpsilon,
    ControllerTransition,
    EpisodeSummary,
    MetaTransition,
)
from hdqn.common.montezuma import N_ACTIONS
from hdqn.common.networks import ControllerQ, MetaQ
from hdqn.learner.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint

VIDEO_SUFFIXES = (".mp4", ".gif")
GOAL_RED = (255, 0, 0)
TEXT_WHITE = (236, 236, 236)
STRIP_HEIGHT = 14  # screen pixels below the play area for the text, before scaling


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a checkpoint-*.pt file, or a run or checkpoints "
                        "directory (its newest checkpoint)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to play (default 10)")
    parser.add_argument("--epsilon", type=float, default=0.1,
                        help="exploration of both levels (default 0.1, the paper's test run; "
                        "0 plays greedily)")
    parser.add_argument("--video", metavar="OUT.mp4|OUT.gif", help="record the play")
    parser.add_argument("--seed", type=int, default=0, help="environment and exploration seed")
    parser.add_argument("--fps", type=int, default=15,
                        help="video frames per second (default 15: real time at frameskip 4)")
    parser.add_argument("--scale", type=int, default=3, help="video upscaling (default 3)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.NAME=VALUE",
                        help="override a value of the checkpoint's config, e.g. "
                        "montezuma.max_episode_steps=500 (repeatable)")


@dataclass
class Agent:
    """The trained networks of a checkpoint, with the config and goals they were trained for."""

    path: Path
    config: Config
    goals: GoalSet
    controller: ControllerQ
    meta: MetaQ
    counters: dict[str, int]


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file as given, or the newest one in a run or checkpoints directory."""
    path = Path(path)
    if not path.is_dir():
        return path
    for folder in (path, path / "checkpoints"):
        newest = latest_checkpoint(folder)
        if newest is not None:
            return newest
    raise CheckpointError(f"{path}: no checkpoint-*.pt in it or in its checkpoints/ folder")


def load_agent(path: str | Path, overrides: Sequence[str] = ()) -> Agent:
    """The checkpoint's online networks in eval mode; CheckpointError when they cannot be used.

    `overrides` ("section.name=value") change the checkpoint's config for this play, e.g. the
    episode length (ConfigError when malformed); one that changes the goals is refused.
    """
    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    try:
        config = from_dict(state["config"])
    except ConfigError as error:
        raise CheckpointError(f"{path}: its config does not fit this hdqn: {error}") from None
    for item in overrides:  # a bad override is the user's ConfigError, not the checkpoint's
        key, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected SECTION.NAME=VALUE")
        set_value(config, key.strip(), text.strip(), from_text=True)
    check_consistency(config)
    try:
        goals = goal_set(config.montezuma)
    except (DetectionError, ValueError) as error:
        raise CheckpointError(f"{path}: the goals of its config cannot be set up here: "
                              f"{error}") from None
    if list(goals.names) != state["goal_names"]:
        raise CheckpointError(f"{path}: written for goals {state['goal_names']}, but its config "
                              f"gives goals {list(goals.names)} here")
    frame_stack = config.montezuma.frame_stack
    controller = ControllerQ(N_ACTIONS, frame_stack)
    meta = MetaQ(len(goals), frame_stack)
    for name, network in (("controller", controller), ("meta", meta)):
        try:
            network.load_state_dict(state[name]["online"])
        except (RuntimeError, KeyError, TypeError) as error:
            first_line = str(error).strip().splitlines()[0]
            raise CheckpointError(f"{path}: the {name} network does not fit "
                                  f"{type(network).__name__}: {first_line}") from None
    return Agent(path, config, goals, controller.eval(), meta.eval(), state["counters"])


class VideoWriter:
    """RGB frames streamed to ffmpeg: H.264 for .mp4, GIF for .gif."""

    def __init__(self, path: Path, width: int, height: int, fps: int) -> None:
        import imageio_ffmpeg

        suffix = path.suffix.lower()
        codec, pixels = ("gif", "pal8") if suffix == ".gif" else ("libx264", "yuv420p")
        self.path, self.size = path, (width, height)
        self._frames = imageio_ffmpeg.write_frames(
            str(path), (width, height), pix_fmt_in="rgb24", pix_fmt_out=pixels, fps=fps,
            codec=codec, macro_block_size=1, quality=None if codec == "gif" else 8,
            ffmpeg_log_level="error")
        self._frames.send(None)
        self.written = 0

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != (self.size[1], self.size[0], 3) or frame.dtype != np.uint8:
            raise ValueError(f"video frame: expected uint8 {(self.size[1], self.size[0], 3)}, "
                             f"got {frame.dtype} {frame.shape}")
        self._frames.send(np.ascontiguousarray(frame))
        self.written += 1

    def close(self) -> None:
        self._frames.close()


def annotate(screen: np.ndarray, box: Sequence[int], goal_name: str, score: float,
             episode: int, step: int, scale: int) -> np.ndarray:
    """The RGB screen upscaled, the goal's box in red, and a text strip below the play."""
    height, width = screen.shape[:2]
    big = cv2.resize(screen, (width * scale, height * scale), interpolation=cv2.INTER_NEAREST)
    frame = np.zeros((big.shape[0] + STRIP_HEIGHT * scale, big.shape[1], 3), np.uint8)
    frame[:big.shape[0]] = big
    top, left, bottom, right = (int(v) * scale for v in box)
    thickness = max(1, scale)
    cv2.rectangle(frame, (left - thickness, top - thickness),
                  (right - 1 + thickness, bottom - 1 + thickness), GOAL_RED, thickness)
    font, font_scale = cv2.FONT_HERSHEY_SIMPLEX, 0.2 * scale
    baseline = big.shape[0] + int(STRIP_HEIGHT * scale * 0.72)
    text_x = 2 * scale
    cv2.putText(frame, "goal:", (text_x, baseline), font, font_scale, TEXT_WHITE, 1,
                cv2.LINE_AA)
    offset = cv2.getTextSize("goal: ", font, font_scale, 1)[0][0]
    cv2.putText(frame, goal_name.replace("_", " "), (text_x + offset, baseline), font,
                font_scale, GOAL_RED, 1, cv2.LINE_AA)
    right_text = f"score {score:.0f}   episode {episode + 1}  step {step + 1}"
    text_width = cv2.getTextSize(right_text, font, font_scale, 1)[0][0]
    cv2.putText(frame, right_text, (frame.shape[1] - text_width - text_x, baseline), font,
                font_scale, TEXT_WHITE, 1, cv2.LINE_AA)
    return frame


class EvalRecorder:
    """The loop's sink: keeps episode summaries and, with a video, draws every step's screen.

    The loop calls `controller_transition` right after each env.step, so `render()` then shows
    the screen that step produced, under the goal that was being pursued.
    """

    def __init__(self, goals: GoalSet, video: VideoWriter | None, scale: int) -> None:
        self.goals, self.video, self.scale = goals, video, scale
        self.envs: Sequence[Any] = ()
        self.summaries: list[EpisodeSummary] = []
        self._scores: dict[int, float] = {}

    def watch(self, envs: Sequence[Any]) -> None:
        self.envs = envs

    def controller_transition(self, transition: ControllerTransition) -> None:
        index = transition.env_index
        score = self._scores.get(index, 0.0) + transition.extrinsic
        self._scores[index] = score
        if self.video is not None:
            self.video.write(annotate(self.envs[index].render(),
                                      self.goals.entity_boxes[transition.goal],
                                      self.goals.names[transition.goal], score,
                                      transition.episode, transition.step, self.scale))

    def meta_transition(self, transition: MetaTransition) -> None:
        """Nothing is learned in an evaluation."""

    def episode_end(self, summary: EpisodeSummary) -> None:
        self._scores.pop(summary.env_index, None)
        self.summaries.append(summary)


def play(agent: Agent, episodes: int, epsilon: float, seed: int,
         video: VideoWriter | None = None, scale: int = 3) -> list[EpisodeSummary]:
    """Play `episodes` episodes through the hierarchical loop; returns their summaries."""
    recorder = EvalRecorder(agent.goals, video, scale)
    loop = montezuma_loop(agent.config, agent.goals, agent.controller, agent.meta, recorder,
                          epsilon2=lambda _step: epsilon, seed=seed, n_envs=1,
                          epsilon1=AnnealedGoalEpsilon(lambda _step: epsilon))
    recorder.watch(loop.envs)
    try:
        loop.run(max_episodes=episodes)
    finally:
        for env in loop.envs:
            env.close()
    return recorder.summaries[:episodes]


def format_table(summaries: Sequence[EpisodeSummary], goals: GoalSet) -> str:
    """Per episode and on average; then how often each goal was chosen and reached."""
    header = (f"{'episode':>7}  {'steps':>6}  {'return':>7}  {'goals chosen':>12}  "
              f"{'goals reached':>13}  {'key':>4}  {'door':>4}")
    lines = [header, "-" * len(header)]
    rows = []
    for number, summary in enumerate(summaries, start=1):
        row = (summary.steps, summary.extrinsic_return, len(summary.goals_chosen),
               len(summary.goals_reached), summary.events.get("key", 0) > 0,
               summary.events.get("door", 0) > 0)
        rows.append(row)
        steps, ret, chosen, reached, key, door = row
        lines.append(f"{number:>7}  {steps:>6}  {ret:>7.1f}  {chosen:>12}  {reached:>13}  "
                     f"{'yes' if key else 'no':>4}  {'yes' if door else 'no':>4}")
    if rows:
        mean = np.mean(np.array(rows, dtype=np.float64), axis=0)
        lines.append("-" * len(header))
        lines.append(f"{'mean':>7}  {mean[0]:>6.1f}  {mean[1]:>7.1f}  {mean[2]:>12.2f}  "
                     f"{mean[3]:>13.2f}  {mean[4]:>4.0%}  {mean[5]:>4.0%}")
    width = max(len(name) for name in goals.names)
    lines += ["", f"{'goal':<{width}}  {'chosen':>6}  {'reached':>7}  {'success':>7}"]
    for goal, name in enumerate(goals.names):
        chosen = sum(s.goals_chosen.count(goal) for s in summaries)
        reached = sum(s.goals_reached.count(goal) for s in summaries)
        success = f"{reached / chosen:.0%}" if chosen else "-"
        lines.append(f"{name:<{width}}  {chosen:>6}  {reached:>7}  {success:>7}")
    return "\n".join(lines)


def _check_arguments(args: argparse.Namespace) -> str | None:
    if args.episodes < 1:
        return f"--episodes must be at least 1, got {args.episodes}"
    if not 0.0 <= args.epsilon <= 1.0:
        return f"--epsilon must lie in [0, 1], got {args.epsilon}"
    if not 1 <= args.scale <= 8:
        return f"--scale must lie in [1, 8], got {args.scale}"
    if not 1 <= args.fps <= 120:
        return f"--fps must lie in [1, 120], got {args.fps}"
    if args.video:
        video = Path(args.video)
        if video.suffix.lower() not in VIDEO_SUFFIXES:
            return f"--video {video}: the file name must end in .mp4 or .gif"
        if not video.parent.is_dir() or not os.access(video.parent, os.W_OK):
            return f"--video {video}: {video.parent} is not a directory this user can write to"
    return None


def run(args: argparse.Namespace) -> int:
    problem = _check_arguments(args)
    if problem:
        print(f"hdqn eval: {problem}", file=sys.stderr)
        return 2
    try:
        agent = load_agent(args.checkpoint, args.overrides)
    except CheckpointError as error:
        print(f"hdqn eval: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(agent.config.actor.torch_threads)
    counters = agent.counters
    print(f"{agent.path}: parameters v{counters.get('param_version', 0)}, "
          f"{counters.get('env_steps', 0)} env steps, "
          f"{counters.get('controller_updates', 0)} controller / "
          f"{counters.get('meta_updates', 0)} meta updates; playing {args.episodes} episode(s) "
          f"at epsilon {args.epsilon:g}, seed {args.seed}", flush=True)
    video = None
    if args.video:
        height, width = SCREEN_SHAPE
        video = VideoWriter(Path(args.video), width * args.scale,
                            (height + STRIP_HEIGHT) * args.scale, args.fps)
    try:
        summaries = play(agent, args.episodes, args.epsilon, args.seed, video, args.scale)
    finally:
        if video is not None:
            video.close()
    print(format_table(summaries, agent.goals))
    if video is not None:
        print(f"video: {video.path} ({video.written} frames at {args.fps} fps)")
    return 0
