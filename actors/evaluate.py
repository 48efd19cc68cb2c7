"""`hdqn eval CHECKPOINT`: play the trained networks and say how well they do.

The checkpoint describes itself (config, agent, domain and goal names), so nothing else is
needed. The play goes through the one hierarchical loop (`make_loop`) with a fixed epsilon for
both levels, 0.1 as in the paper's test run, 0 for greedy play. A table gives per episode and
on average the extrinsic return, the goals chosen and reached, and the domain's events (key
taken, door opened). With `--video` every step's screen is written, upscaled, with the current
goal's box in red and the goal's name and the score in a strip below it (the paper's Figure 5),
streamed to ffmpeg so memory stays one frame whatever the length; `--max-steps` ends an episode
of an agent that stalls.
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
from torch import nn

from hdqn.actors.policy import make_loop, make_networks
from hdqn.common.agents import agent_named
from hdqn.common.algo.exploration import AnnealedGoalEpsilon
from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary, MetaTransition
from hdqn.common.config import Config, ConfigError, apply_overrides, from_dict
from hdqn.common.domains import Domain, make_domain
from hdqn.common.failures import no_space, out_of_space
from hdqn.common.model.checkpoint import (
    CheckpointError,
    check_fits,
    latest_checkpoint,
    load_checkpoint,
)
from hdqn.common.model.networks import prepare_torch

VIDEO_SUFFIXES = (".mp4", ".gif")
VIDEO_WIDTH = 480  # pixels a video is scaled to, about, unless --scale says otherwise
GIF_MAX_FRAMES = 1_500
FLAT_LABEL = "flat DQN"
GOAL_RED = (255, 0, 0)
TEXT_WHITE = (236, 236, 236)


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
    parser.add_argument("--scale", type=int,
                        help="video upscaling (default: about 480 pixels wide)")
    parser.add_argument("--gif-stride", type=int, default=4,
                        help="a .gif keeps every Nth frame (default 4; .mp4 keeps all)")
    parser.add_argument("--max-steps", type=int,
                        help="end an episode after this many steps (a stalled agent)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.NAME=VALUE",
                        help="override a value of the checkpoint's config, e.g. "
                        "montezuma.max_episode_steps=500 (repeatable)")


@dataclass
class Agent:
    """The trained networks of a checkpoint, with the config and domain they were trained for."""

    path: Path
    config: Config
    domain: Domain
    networks: dict[str, nn.Module]
    counters: dict[str, int]


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file as given, or the newest one in a run or checkpoints directory."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file or directory; give a "
                              f"checkpoint-*.pt file, or a run directory (runs/NAME) with one")
    if not path.is_dir():
        return path
    for folder in (path, path / "checkpoints"):
        newest = latest_checkpoint(folder)
        if newest is not None:
            return newest
    raise CheckpointError(f"{path}: no checkpoint-*.pt in it or in its checkpoints/ folder; "
                          f"a learner writes one every learner.checkpoint_every_s and when it "
                          f"stops: wait for it, or give another run")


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
    apply_overrides(config, overrides)  # a bad override is the user's ConfigError
    try:
        domain = make_domain(config)
    except (RuntimeError, ValueError) as error:
        raise CheckpointError(f"{path}: the domain of its config cannot be set up here: "
                              f"{error}") from None
    networks = make_networks(agent_named(config.run.agent), domain)
    check_fits(state, path, goal_names=domain.goal_names, networks=networks)
    for name, network in networks.items():
        network.load_state_dict(state["networks"][name]["online"])
    return Agent(path, config, domain, networks, state["counters"])


class VideoWriter:
    """RGB frames streamed to ffmpeg: H.264 for .mp4, GIF for .gif; opened on the first frame
    (whose size every later frame must have).

    A GIF stores every frame whole (an hour of play is gigabytes), so for .gif only every
    `stride`-th frame is kept and at most GIF_MAX_FRAMES frames are written.
    """

    def __init__(self, path: Path, fps: int, stride: int = 1) -> None:
        self.path, self.fps = path, fps
        self.gif = path.suffix.lower() == ".gif"
        self.stride = stride if self.gif else 1
        self.size: tuple[int, int] | None = None
        self._frames: Any = None
        self.seen = 0
        self.written = 0

    def write(self, frame: np.ndarray) -> None:
        self.seen += 1
        if (self.seen - 1) % self.stride or (self.gif and self.written >= GIF_MAX_FRAMES):
            return
        if self._frames is None:
            import imageio_ffmpeg

            self.size = (frame.shape[1], frame.shape[0])
            codec, pixels = ("gif", "pal8") if self.gif else ("libx264", "yuv420p")
            self._frames = imageio_ffmpeg.write_frames(
                str(self.path), self.size, pix_fmt_in="rgb24", pix_fmt_out=pixels,
                fps=max(1, self.fps // self.stride), codec=codec, macro_block_size=1,
                quality=None if self.gif else 8, ffmpeg_log_level="error")
            self._send(None)
        self._send(np.ascontiguousarray(frame))
        self.written += 1

    def _send(self, frame: np.ndarray | None) -> None:
        try:
            self._frames.send(frame)
        except OSError:  # ffmpeg stopped; its own lines above say why
            if out_of_space(self.path.parent):
                raise no_space(str(self.path)) from None
            raise

    def close(self) -> None:
        """End ffmpeg. A video it did not write is an error: closing never reads ffmpeg's exit
        code, and a disk that fills before the header is written leaves no file behind."""
        if self._frames is None:
            return
        self._frames.close()
        if not self.path.is_file() or self.path.stat().st_size == 0:
            if out_of_space(self.path.parent):
                raise no_space(str(self.path))
            raise OSError(f"ffmpeg wrote no video to {self.path}; its own lines above say why")


def annotate(screen: np.ndarray, box: Sequence[int] | None, goal_name: str, score: float,
             episode: int, step: int, scale: int) -> np.ndarray:
    """The RGB screen upscaled, the goal's box in red, and a text strip below the play."""
    height, width = screen.shape[:2]
    big = cv2.resize(screen, (width * scale, height * scale), interpolation=cv2.INTER_NEAREST)
    strip = max(14 * scale, big.shape[1] // 12)
    strip += (big.shape[0] + strip) % 2  # H.264's 4:2:0 frames have an even height
    frame = np.zeros((big.shape[0] + strip, big.shape[1], 3), np.uint8)
    frame[:big.shape[0]] = big
    if box is not None:
        top, left, bottom, right = (int(v) * scale for v in box)
        thickness = max(1, scale)
        cv2.rectangle(frame, (left - thickness, top - thickness),
                      (right - 1 + thickness, bottom - 1 + thickness), GOAL_RED, thickness)
    font, font_scale = cv2.FONT_HERSHEY_SIMPLEX, strip / 70
    baseline = big.shape[0] + int(strip * 0.72)
    text_x = strip // 7
    cv2.putText(frame, "goal:", (text_x, baseline), font, font_scale, TEXT_WHITE, 1,
                cv2.LINE_AA)
    offset = cv2.getTextSize("goal: ", font, font_scale, 1)[0][0]
    cv2.putText(frame, goal_name.replace("_", " "), (text_x + offset, baseline), font,
                font_scale, GOAL_RED, 1, cv2.LINE_AA)
    right_text = f"score {score:.2f}".rstrip("0").rstrip(".") + \
        f"   episode {episode + 1}  step {step + 1}"
    text_width = cv2.getTextSize(right_text, font, font_scale, 1)[0][0]
    cv2.putText(frame, right_text, (frame.shape[1] - text_width - text_x, baseline), font,
                font_scale, TEXT_WHITE, 1, cv2.LINE_AA)
    return frame


class EvalRecorder:
    """The loop's sink: keeps episode summaries and, with a video, draws every step's screen.

    The loop calls `controller_transition` right after each env.step, so the domain's
    `render` then shows the screen that step produced, under the goal that was being pursued.
    """

    def __init__(self, domain: Domain, flat: bool, video: VideoWriter | None,
                 scale: int | None) -> None:
        self.domain, self.flat, self.video, self.scale = domain, flat, video, scale
        self.envs: Sequence[Any] = ()
        self.summaries: list[EpisodeSummary] = []
        self._scores: dict[int, float] = {}

    def watch(self, envs: Sequence[Any]) -> None:
        self.envs = envs

    def controller_transition(self, transition: ControllerTransition) -> None:
        index = transition.env_index
        score = self._scores.get(index, 0.0) + transition.extrinsic
        self._scores[index] = score
        if self.video is None:
            return
        env = self.envs[index]
        screen = self.domain.render(env)
        scale = self.scale or max(1, round(VIDEO_WIDTH / screen.shape[1]))
        if self.flat:
            box, name = None, f"none ({FLAT_LABEL})"
        else:
            box = self.domain.goal_box(env, transition.goal)
            name = self.domain.goal_names[transition.goal]
        self.video.write(annotate(screen, box, name, score, transition.episode,
                                  transition.step, scale))

    def meta_transition(self, transition: MetaTransition) -> None:
        """Nothing is learned in an evaluation."""

    def episode_end(self, summary: EpisodeSummary) -> None:
        self._scores.pop(summary.env_index, None)
        self.summaries.append(summary)


def play(agent: Agent, episodes: int, epsilon: float, seed: int,
         video: VideoWriter | None = None, scale: int | None = None,
         max_steps: int | None = None, recorder: EvalRecorder | None = None
         ) -> list[EpisodeSummary]:
    """Play `episodes` episodes through the hierarchical loop; returns their summaries.
    `recorder` replaces the sink that keeps them (one that also watches every step)."""
    flat = not agent_named(agent.config.run.agent).hierarchical
    recorder = recorder or EvalRecorder(agent.domain, flat, video, scale)
    loop = make_loop(agent.config, agent.domain, agent.networks, recorder,
                     epsilon=lambda _step: epsilon, seed=seed, n_envs=1,
                     epsilon1=AnnealedGoalEpsilon(lambda _step: epsilon),
                     max_episode_steps=max_steps)
    recorder.watch(loop.envs)
    try:
        loop.run(max_episodes=episodes)
    finally:
        for env in loop.envs:
            env.close()
    return recorder.summaries[:episodes]


def format_table(summaries: Sequence[EpisodeSummary], domain: Domain, flat: bool = False) -> str:
    """Per episode and on average; then how often each goal chosen was chosen and reached,
    and which were never chosen (flat DQN chooses no goals)."""
    events = domain.events
    header = (f"{'episode':>7}  {'steps':>6}  {'return':>7}  {'goals chosen':>12}  "
              f"{'goals reached':>13}" + "".join(f"  {event:>5}" for event in events))
    lines = [header, "-" * len(header)]
    rows = []
    for number, summary in enumerate(summaries, start=1):
        row = (summary.steps, summary.extrinsic_return, len(summary.goals_chosen),
               len(summary.goals_reached),
               *(summary.events.get(event, 0) > 0 for event in events))
        rows.append(row)
        steps, ret, chosen, reached, *happened = row
        lines.append(f"{number:>7}  {steps:>6}  {ret:>7.2f}  {chosen:>12}  {reached:>13}"
                     + "".join(f"  {'yes' if h else 'no':>5}" for h in happened))
    if rows:
        mean = np.mean(np.array(rows, dtype=np.float64), axis=0)
        lines.append("-" * len(header))
        lines.append(f"{'mean':>7}  {mean[0]:>6.1f}  {mean[1]:>7.2f}  {mean[2]:>12.2f}  "
                     f"{mean[3]:>13.2f}" + "".join(f"  {m:>5.0%}" for m in mean[4:]))
    if flat:
        return "\n".join(lines)
    width = max(len(name) for name in domain.goal_names)
    lines += ["", f"{'goal':<{width}}  {'chosen':>6}  {'reached':>7}  {'success':>7}"]
    never = []
    for goal, name in enumerate(domain.goal_names):
        chosen = sum(s.goals_chosen.count(goal) for s in summaries)
        reached = sum(s.goals_reached.count(goal) for s in summaries)
        if not chosen:  # of many goals, a layout may hold few
            never.append(name)
            continue
        lines.append(f"{name:<{width}}  {chosen:>6}  {reached:>7}  {reached / chosen:>7.0%}")
    if never:
        lines.append(f"never chosen: {', '.join(never)}")
    return "\n".join(lines)


def _check_arguments(args: argparse.Namespace) -> str | None:
    if args.episodes < 1:
        return f"--episodes must be at least 1, got {args.episodes}"
    if not 0.0 <= args.epsilon <= 1.0:
        return f"--epsilon must lie in [0, 1], got {args.epsilon}"
    if args.scale is not None and not 1 <= args.scale <= 8:
        return f"--scale must lie in [1, 8], got {args.scale}"
    if not 1 <= args.fps <= 120:
        return f"--fps must lie in [1, 120], got {args.fps}"
    if args.gif_stride < 1:
        return f"--gif-stride must be at least 1, got {args.gif_stride}"
    if args.max_steps is not None and args.max_steps < 1:
        return f"--max-steps must be at least 1, got {args.max_steps}"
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
    agent = load_agent(args.checkpoint, args.overrides)
    prepare_torch(agent.config.actor.torch_threads)
    counters = agent.counters
    updates = " / ".join(f"{counters.get(f'{name}_updates', 0)} {name}"
                         for name in agent.networks)
    print(f"{agent.path}: {agent.config.run.agent} on {agent.domain.name}, parameters "
          f"v{counters.get('param_version', 0)}, {counters.get('env_steps', 0)} env steps, "
          f"{updates} updates; playing {args.episodes} episode(s) at epsilon "
          f"{args.epsilon:g}, seed {args.seed}", flush=True)
    video = None
    if args.video:
        video = VideoWriter(Path(args.video), args.fps, stride=args.gif_stride)
        if video.gif:
            print(f"video: a GIF keeps every {video.stride}th frame and at most "
                  f"{GIF_MAX_FRAMES} frames (.mp4 keeps them all, far smaller)", flush=True)
    try:
        summaries = play(agent, args.episodes, args.epsilon, args.seed, video, args.scale,
                         args.max_steps)
    finally:
        if video is not None:
            video.close()
    print(format_table(summaries, agent.domain,
                       flat=not agent_named(agent.config.run.agent).hierarchical))
    if video is not None:
        size = video.path.stat().st_size if video.path.exists() else 0
        print(f"video: {video.path} ({video.written} frames at "
              f"{max(1, args.fps // video.stride)} fps, {size / 2**20:.1f} MiB)")
    return 0
