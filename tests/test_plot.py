"""`hdqn plot RUN_DIR` on metrics written as the learner writes them, finished or in progress."""

from __future__ import annotations

import csv
import subprocess

import numpy as np
import pytest

from hdqn.learner.plots import (
    FIGURES,
    binned_ratio,
    goal_counts,
    joint_training_start,
    read_scalars,
)
from tests.conftest import hdqn_command

GOALS = ("left_door", "right_door", "middle_ladder", "bottom_left_ladder",
         "bottom_right_ladder", "key")
PHASE1_STEPS = 20_000


def write_metrics(path, seconds: int = 120, steps_per_s: int = 500, seed: int = 0) -> None:
    """A run's scalars.csv as the learner writes it: csv module rows, one call per group."""
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(["wall_time", "step", "tag", "value"])
        start, updates = 1_700_000_000.0, 0
        for second in range(seconds):
            now, env_steps = start + second, (second + 1) * steps_per_s
            progress = second / seconds
            rows = {"actors/extrinsic_return": 400.0 * progress, "actors/episodes": 2.0,
                    "actors/param_lag": float(rng.integers(0, 3))}
            for name in GOALS:
                chosen = float(rng.integers(1, 5))
                rows[f"goals/chosen/{name}"] = chosen
                rows[f"goals/success/{name}"] = progress if name == "key" else 0.5
            for tag, value in rows.items():
                out.writerow([f"{now:.3f}", env_steps, tag, f"{value:.6g}"])
            updates += steps_per_s // 4
            epsilon2 = 1.0 if env_steps < PHASE1_STEPS else max(0.1, 1 - env_steps / 100_000)
            for tag, value in {"learner/updates_per_s": 125.0, "learner/epsilon": epsilon2,
                               "learner/env_steps": float(env_steps),
                               "controller/loss": 1.0 / (1 + second),
                               "meta/loss": 2.0 / (1 + second),
                               "controller/mean_q": 0.01 * second,
                               "meta/mean_q": 0.5 * second}.items():
                out.writerow([f"{now:.3f}", updates, tag, f"{value:.6g}"])


def test_the_readers_figures_are_the_written_ones(tmp_path):
    csv_path = tmp_path / "run" / "metrics" / "scalars.csv"
    write_metrics(csv_path)
    scalars = read_scalars(csv_path)
    assert scalars.skipped == 0
    assert scalars.goal_names() == list(GOALS)
    returns = scalars.get("actors/extrinsic_return")
    assert len(returns) == 120 and returns.value[-1] == pytest.approx(400 * 119 / 120, rel=1e-5)
    # The first logged env step past the phase-1 length, where epsilon2 begins to fall.
    assert joint_training_start(scalars) == PHASE1_STEPS
    step, chosen, reached = goal_counts(scalars, "key")
    _, ratio = binned_ratio(step, reached, chosen, np.array([0.0, 30_000.0, 60_500.0]))
    assert ratio[0] < 0.3 < 0.6 < ratio[1]  # the key's success ratio rises as written


def test_plot_writes_the_figures_of_a_run(tmp_path):
    run_dir = tmp_path / "run"
    write_metrics(run_dir / "metrics" / "scalars.csv")
    result = subprocess.run(hdqn_command("plot", str(run_dir)), capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    for name in FIGURES:
        png = run_dir / "plots" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(png) in result.stdout
    assert "malformed" not in result.stderr


def test_plot_of_a_run_in_progress_leaves_out_the_line_being_written(tmp_path):
    run_dir = tmp_path / "run"
    csv_path = run_dir / "metrics" / "scalars.csv"
    write_metrics(csv_path, seconds=10)
    whole = read_scalars(csv_path)
    with open(csv_path, "a", newline="") as handle:
        handle.write("1700000011.000,5500,actors/extrinsic_return,4")  # "400" half written
    partial = read_scalars(csv_path)
    assert partial.skipped == 0
    assert np.array_equal(partial.get("actors/extrinsic_return").value,
                          whole.get("actors/extrinsic_return").value)
    # Only a few seconds in: no meta updates, no learner rates yet; the plots still come.
    lines = csv_path.read_text().splitlines(keepends=True)
    kept = [line for line in lines if "meta/" not in line and "learner/" not in line]
    csv_path.write_text("".join(kept))
    out = tmp_path / "figures"
    result = subprocess.run(hdqn_command("plot", str(run_dir), "--out", str(out)),
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FIGURES)


def test_plot_refuses_what_is_not_a_run_with_a_clear_message(tmp_path):
    result = subprocess.run(hdqn_command("plot", str(tmp_path)), capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2
    assert "no metrics file" in result.stderr and "Traceback" not in result.stderr
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n")
    result = subprocess.run(hdqn_command("plot", str(other)), capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2
    assert "expected the header" in result.stderr and "Traceback" not in result.stderr


def test_malformed_rows_are_counted_and_left_out(tmp_path):
    csv_path = tmp_path / "scalars.csv"
    write_metrics(csv_path, seconds=3)
    with open(csv_path, "a", newline="") as handle:
        handle.write("garbage\r\n1700000100.000,x,actors/steps,1\r\n")
    scalars = read_scalars(csv_path)
    assert scalars.skipped == 2
    assert len(scalars.get("actors/extrinsic_return")) == 3
