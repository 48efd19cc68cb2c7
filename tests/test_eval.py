"""`hdqn eval CHECKPOINT` plays a checkpoint, records what it did, and refuses a bad one."""

from __future__ import annotations

import re
import subprocess

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from hdqn.actors.evaluate import GIF_MAX_FRAMES
from hdqn.common.agents import agent_named
from hdqn.common.cli import main
from hdqn.common.config import load_config, to_dict
from hdqn.common.domains import make_domain
from hdqn.common.model.checkpoint import save_checkpoint
from hdqn.learner.dqn import make_learners
from tests.conftest import hdqn_command

# One live run per module, on one xdist worker (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("eval")

SCALE = 3  # the default: Montezuma's 160-pixel screen about 480 pixels wide
STRIP = 14  # screen pixels of text below the play
SHORT = ("--set", "montezuma.max_episode_steps=200")
DOMAIN = make_domain(load_config(profile="test"))
BOXES = np.array(DOMAIN.goals.entity_boxes)


def _checkpoint(directory, goal_names=None, agent="hdqn", **config_changes):
    config = to_dict(load_config(None, [f"run.agent={agent}"], profile="test"))
    for key, value in config_changes.items():
        section, name = key.split("__")
        config[section][name] = value
    torch.manual_seed(0)
    learners = make_learners(agent_named(agent), load_config(profile="test").learner, DOMAIN,
                             torch.device("cpu"))
    return save_checkpoint(directory, networks={name: learner.state_dict()
                                                for name, learner in learners.items()},
                           counters={"env_steps": 1000, "param_version": 3},
                           schedule={"phase": 1, "epsilon": 1.0}, config=config,
                           goal_names=goal_names or DOMAIN.goal_names)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("checkpoints"))


def _eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(hdqn_command("eval", *args), capture_output=True, text=True,
                          timeout=120)


def _episode_rows(stdout: str) -> list[list[str]]:
    return [line.split() for line in stdout.splitlines() if re.match(r"^\s+\d+\s+\d+\s", line)]


def _goal_rows(stdout: str, names) -> dict[str, tuple[int, int]]:
    rows = {}
    for line in stdout.splitlines():
        parts = line.split()
        if parts and parts[0] in names:
            rows[parts[0]] = (int(parts[1]), int(parts[2]))
    return rows


def _boxes_drawn(frame: np.ndarray, boxes: np.ndarray) -> list[int]:
    """Goals whose box outline (drawn just outside the box, SCALE px wide) is red."""
    red = (frame[..., 0] > 170) & (frame[..., 1] < 80) & (frame[..., 2] < 80)
    drawn = []
    for goal, (top, left, bottom, right) in enumerate(boxes * SCALE):
        outer = red[top - SCALE:bottom + SCALE, left - SCALE:right + SCALE]
        ring = np.ones(outer.shape, bool)
        ring[SCALE:-SCALE, SCALE:-SCALE] = False
        if outer[ring].mean() > 0.8:
            drawn.append(goal)
    return drawn


@pytest.mark.slow
def test_eval_plays_and_its_video_shows_the_chosen_goals_boxes(checkpoint, tmp_path):
    video = tmp_path / "play.mp4"
    result = _eval(str(checkpoint), "--episodes", "2", "--seed", "3", *SHORT,
                   "--video", str(video))
    assert result.returncode == 0, result.stderr
    episodes = _episode_rows(result.stdout)
    assert [row[0] for row in episodes] == ["1", "2"]
    assert re.search(r"^\s+mean\s", result.stdout, re.M)
    steps = sum(int(row[1]) for row in episodes)
    assert all(1 <= int(row[1]) <= 200 for row in episodes)

    frames = iio.imread(video, index=None)
    assert frames.shape == (steps, (210 + STRIP) * SCALE, 160 * SCALE, 3)
    drawn_per_frame = [_boxes_drawn(frame, BOXES) for frame in frames]
    assert all(len(drawn) == 1 for drawn in drawn_per_frame)  # one red goal box on each frame
    chosen = {name for name, (times, _) in _goal_rows(result.stdout, DOMAIN.goal_names).items()
              if times}
    assert {DOMAIN.goal_names[d[0]] for d in drawn_per_frame} == chosen
    strip = frames[:, 210 * SCALE:]
    assert (strip.max(axis=(1, 2, 3)) > 200).all()  # the goal's name and the score

    # The recording does not change the play: the same seed plays the same episodes.
    again = _eval(str(checkpoint), "--episodes", "2", "--seed", "3", *SHORT)
    assert again.returncode == 0, again.stderr
    assert _episode_rows(again.stdout) == episodes


@pytest.mark.slow
def test_a_gif_keeps_every_nth_frame_and_max_steps_ends_a_stalled_episode(checkpoint, tmp_path):
    video = tmp_path / "play.gif"
    result = _eval(str(checkpoint.parent), "--episodes", "2", "--epsilon", "0",
                   "--max-steps", "60", "--video", str(video))
    assert result.returncode == 0, result.stderr
    steps = [int(row[1]) for row in _episode_rows(result.stdout)]
    assert len(steps) == 2 and max(steps) <= 60  # greedy at v0 stalls: --max-steps ends it
    frames = iio.imread(video, index=None)[..., :3]
    assert len(frames) == -(-sum(steps) // 4) <= GIF_MAX_FRAMES  # every 4th (the default)
    assert all(len(_boxes_drawn(frame, BOXES)) == 1 for frame in frames)
    assert "every 4th frame" in result.stdout


def test_a_flat_dqn_checkpoint_plays_without_goals(tmp_path):
    flat = _checkpoint(tmp_path / "flat", agent="dqn")
    result = _eval(str(flat), "--episodes", "1", "--max-steps", "30")
    assert result.returncode == 0, result.stderr
    assert "dqn on montezuma" in result.stdout
    assert len(_episode_rows(result.stdout)) == 1
    assert not _goal_rows(result.stdout, DOMAIN.goal_names)  # it chooses no goals


def _refusal(capsys, *args: str, code: int = 4) -> str:
    """The one line of a refused eval: 4 for a checkpoint that cannot be used, 2 for a bad
    option (`hdqn --help`)."""
    assert main(["eval", *args]) == code
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("hdqn eval:")]
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    return lines[0]


def test_a_damaged_checkpoint_is_refused_in_one_line(checkpoint, tmp_path, capsys):
    data = checkpoint.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 3])
    assert "not a readable checkpoint" in _refusal(capsys, str(truncated))
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    damaged = tmp_path / "flipped.pt"
    damaged.write_bytes(bytes(flipped))
    assert "corrupted" in _refusal(capsys, str(damaged))
    assert "no such checkpoint" in _refusal(capsys, str(tmp_path / "missing.pt"))
    assert "no checkpoint-*.pt" in _refusal(capsys, str(tmp_path))


def test_a_checkpoint_of_another_schema_goal_set_or_network_is_refused(checkpoint, tmp_path,
                                                                       capsys):
    payload = torch.load(checkpoint, weights_only=True)
    payload["schema"] = 99
    future = tmp_path / "future.pt"
    torch.save(payload, future)
    assert "schema version 99" in _refusal(capsys, str(future))

    renamed = _checkpoint(tmp_path / "renamed",
                          goal_names=["door a", "door b", "ladder a", "ladder b", "ladder c",
                                      "key"])
    assert "written for goals" in _refusal(capsys, str(renamed))
    assert "written for goals" in _refusal(capsys, str(checkpoint), "--set",
                                           "montezuma.include_rope=true")
    other_stack = _checkpoint(tmp_path / "stack", montezuma__frame_stack=2)
    assert "does not fit" in _refusal(capsys, str(other_stack))
    unknown_key = _checkpoint(tmp_path / "unknown", montezuma__colour="red")
    assert "config does not fit" in _refusal(capsys, str(unknown_key))


def test_bad_options_are_refused_before_playing(checkpoint, capsys):
    assert "must end in .mp4 or .gif" in _refusal(capsys, str(checkpoint), "--video", "a.avi",
                                                  code=2)
    assert "--epsilon" in _refusal(capsys, str(checkpoint), "--epsilon", "1.5", code=2)
    assert "--episodes" in _refusal(capsys, str(checkpoint), "--episodes", "0", code=2)
    assert "--max-steps" in _refusal(capsys, str(checkpoint), "--max-steps", "0", code=2)
    assert "unknown config key" in _refusal(capsys, str(checkpoint), "--set", "replay.nope=1",
                                            code=2)
