"""`hdqn plot RUN_DIR`: the paper's Figure 6 and the learner's health, from a run's metrics.

The learner appends one row per scalar to <run_dir>/metrics/scalars.csv (wall_time, step, tag,
value). This module reads it as it stands, also while the run goes on: the last line, when the
learner is half way through writing it, is left out. It draws

- fig6a_extrinsic_reward.png: extrinsic reward per episode over training (Figure 6a);
- fig6b_key_success.png: the success ratio of the goal "key" (Figure 6b; of the keys of every
  colour together where a MiniGrid family has them), and how often it is chosen;
- fig6c_goal_success.png: the success % of each goal chosen over time, and each goal's share
  of the choices (Figure 6c);
- learner.png: both networks' losses and mean Q, updates/s, and the actors' parameter lag.

Actor rows are means (or sums, for goal counts) over the episodes reported in one second, so
curves are episode-weighted means over equal spans of environment steps. A dashed line marks
the start of joint training (phase 2), where epsilon2 starts to fall. Runs of flat DQN show
their reward and their network's loss (it chooses no goals).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from array import array
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdqn.common.failures import BadInput

HEADER = ["wall_time", "step", "tag", "value"]
NETWORK_COLOURS = (("controller", "tab:blue"), ("meta", "tab:orange"), ("q", "tab:green"))
CHOSEN, SUCCESS = "goals/chosen/", "goals/success/"
FIGURES = ("fig6a_extrinsic_reward.png", "fig6b_key_success.png", "fig6c_goal_success.png",
           "learner.png")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", help="a run directory (or its metrics/scalars.csv)")
    parser.add_argument("--out", help="where the PNGs go (default RUN_DIR/plots)")
    parser.add_argument("--bins", type=int, default=40,
                        help="spans of steps each curve is averaged over (default 40)")


class MetricsError(BadInput):
    """Metrics that cannot be plotted: no file, or not the learner's CSV."""


@dataclass(frozen=True)
class Series:
    """One tag's rows, in file order."""

    wall_time: np.ndarray  # float64 seconds
    step: np.ndarray  # float64
    value: np.ndarray  # float64

    def __len__(self) -> int:
        return len(self.step)

    def at(self, other: Series) -> np.ndarray:
        """This tag's value on each row of `other` written in the same call (NaN if none)."""
        lookup = dict(zip(zip(self.wall_time.tolist(), self.step.tolist(), strict=True),
                          self.value.tolist(), strict=True))
        return np.array([lookup.get(key, math.nan) for key in
                         zip(other.wall_time.tolist(), other.step.tolist(), strict=True)])


@dataclass(frozen=True)
class Scalars:
    series: dict[str, Series]
    skipped: int  # malformed rows left out (a partial last line is not counted)

    def get(self, tag: str) -> Series | None:
        return self.series.get(tag)

    def goal_names(self) -> list[str]:
        """Goals in the order the learner writes them."""
        return [tag[len(CHOSEN):] for tag in self.series if tag.startswith(CHOSEN)]


def metrics_file(run_dir: str | Path) -> Path:
    path = Path(run_dir)
    if path.is_file():
        return path
    csv_path = path / "metrics" / "scalars.csv"
    if not csv_path.is_file():
        raise MetricsError(f"{csv_path}: no metrics file (is {path} a run directory, and has its "
                           f"learner started?)")
    return csv_path


def _complete_lines(lines: Iterable[str]) -> Iterator[str]:
    """Lines that end in a newline: a line without one is still being written."""
    for line in lines:
        if line.endswith("\n"):
            yield line


def read_scalars(path: str | Path) -> Scalars:
    """All rows of a scalars.csv, by tag; malformed rows are counted and left out."""
    columns: dict[str, tuple[array, array, array]] = {}
    skipped = 0
    with open(path, newline="", encoding="utf-8", errors="replace") as handle:
        rows = csv.reader(_complete_lines(handle))
        first = next(rows, None)
        if first is not None and first != HEADER:
            raise MetricsError(f"{path}: expected the header {','.join(HEADER)}, got "
                               f"{','.join(first)[:200]!r}")
        for row in rows:
            try:
                wall_time, step, tag, value = row
                numbers = (float(wall_time), float(step), float(value))
            except ValueError:
                skipped += 1
                continue
            if not tag or not all(math.isfinite(n) for n in numbers[:2]):
                skipped += 1
                continue
            target = columns.setdefault(tag, (array("d"), array("d"), array("d")))
            for column, number in zip(target, numbers, strict=True):
                column.append(number)
    series = {tag: Series(*(np.frombuffer(column, dtype=np.float64) for column in cols))
              for tag, cols in columns.items()}
    return Scalars(series, skipped)


def bin_edges(steps: Iterable[np.ndarray], bins: int) -> np.ndarray:
    """`bins` equal spans over the range of all given steps."""
    values = [s for s in steps if len(s)]
    if not values:
        return np.array([0.0, 1.0])
    low = min(float(s.min()) for s in values)
    high = max(float(s.max()) for s in values)
    if high <= low:
        high = low + 1.0
    return np.linspace(low, high, bins + 1)


def binned_ratio(step: np.ndarray, numerator: np.ndarray, denominator: np.ndarray,
                 edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres, sum numerator / sum denominator) of the spans whose denominator is > 0."""
    keep = np.isfinite(numerator) & np.isfinite(denominator)
    index = np.clip(np.searchsorted(edges, step[keep], side="right") - 1, 0, len(edges) - 2)
    top = np.bincount(index, numerator[keep], minlength=len(edges) - 1)
    bottom = np.bincount(index, denominator[keep], minlength=len(edges) - 1)
    filled = bottom > 0
    centres = (edges[:-1] + edges[1:]) / 2
    return centres[filled], top[filled] / bottom[filled]


def binned_mean(series: Series, edges: np.ndarray,
                weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(centres, weighted mean of the values) per span that has rows."""
    weight = np.ones(len(series)) if weights is None else np.nan_to_num(weights, nan=0.0)
    finite = np.isfinite(series.value)
    return binned_ratio(series.step[finite], (series.value * weight)[finite], weight[finite],
                        edges)


def joint_training_start(scalars: Scalars) -> float | None:
    """The env step where h-DQN's epsilon2 first drops below its first value, if it has."""
    epsilon2, env_steps = scalars.get("learner/epsilon"), scalars.get("learner/env_steps")
    if epsilon2 is None or env_steps is None or not len(epsilon2) or not scalars.goal_names():
        return None
    steps = env_steps.at(epsilon2)
    falling = np.flatnonzero(epsilon2.value < epsilon2.value[0] - 1e-9)
    if not falling.size:
        return None
    step = steps[falling[0]]
    return float(step) if math.isfinite(step) else None


def goal_counts(scalars: Scalars, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, times chosen, times reached) of one goal per row."""
    chosen = scalars.get(CHOSEN + name)
    if chosen is None:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    success = scalars.get(SUCCESS + name)
    # goals/success is written only for rows where the goal was chosen: elsewhere 0 reached.
    ratio = np.zeros(len(chosen)) if success is None else np.nan_to_num(success.at(chosen))
    return chosen.step, chosen.value, np.rint(ratio * chosen.value)


def key_goals(scalars: Scalars) -> list[str]:
    """The goals that are keys: "key", or one per colour ("red_key", ...) in MiniGrid."""
    return [name for name in scalars.goal_names() if name == "key" or name.endswith("_key")]


def summed_counts(scalars: Scalars, names: list[str]) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray, Series | None]:
    """(env steps, times chosen, times reached, rows) of several goals together, per row."""
    if not names:
        return np.zeros(0), np.zeros(0), np.zeros(0), None
    rows = scalars.series[CHOSEN + names[0]]
    chosen, reached = np.zeros(len(rows)), np.zeros(len(rows))
    for name in names:
        own = scalars.series[CHOSEN + name]
        _, _, hits = goal_counts(scalars, name)
        chosen += np.nan_to_num(own.at(rows))
        reached += np.nan_to_num(Series(own.wall_time, own.step, hits).at(rows))
    return rows.step, chosen, reached, rows


def chosen_goals(scalars: Scalars) -> list[str]:
    """The goals chosen at least once (of many goals, a layout may hold few)."""
    return [name for name in scalars.goal_names()
            if np.nansum(scalars.series[CHOSEN + name].value) > 0]


def choices_per_row(scalars: Scalars, rows: Series) -> np.ndarray:
    """All goals chosen (of any goal) on each row of `rows`."""
    total = np.zeros(len(rows))
    for name in scalars.goal_names():
        total += np.nan_to_num(scalars.series[CHOSEN + name].at(rows))
    return total


def _no_data(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} yet", ha="center", va="center", transform=ax.transAxes,
            color="0.4")


def _mark_phase(ax, start: float | None) -> None:
    if start is not None:
        ax.axvline(start, color="0.4", linestyle="--", linewidth=1,
                   label="joint training starts")


def plot_reward(scalars: Scalars, bins: int, phase2: float | None, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    returns = scalars.get("actors/extrinsic_return")
    if returns is None or not len(returns):
        _no_data(ax, "episodes")
    else:
        episodes = scalars.get("actors/episodes")
        weights = episodes.at(returns) if episodes is not None else np.ones(len(returns))
        edges = bin_edges([returns.step], bins)
        ax.scatter(returns.step, returns.value, s=6, color="tab:blue", alpha=0.25,
                   label="mean of the episodes reported in one second")
        centres, means = binned_mean(returns, edges, weights)
        ax.plot(centres, means, color="tab:blue", linewidth=2,
                label=f"mean per episode, {bins} spans")
        _mark_phase(ax, phase2)
        ax.legend(loc="upper left", fontsize=8)
    ax.set(title="(a) Total extrinsic reward per episode", xlabel="environment steps",
           ylabel="extrinsic reward")
    return _save(fig, path)


def plot_key(scalars: Scalars, bins: int, phase2: float | None, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    keys = key_goals(scalars)
    step, chosen, reached, rows = summed_counts(scalars, keys)
    if rows is None:
        _no_data(ax, "choices of the key")
    else:
        edges = bin_edges([step], bins)
        centres, ratio = binned_ratio(step, reached, chosen, edges)
        ax.plot(centres, ratio, color="tab:red", linewidth=2, marker=".",
                label="success ratio: reached / chosen")
        total = choices_per_row(scalars, rows)
        centres, share = binned_ratio(step, chosen, total, edges)
        ax.plot(centres, share, color="tab:gray", linewidth=1.5,
                label="share of all goals chosen")
        _mark_phase(ax, phase2)
        ax.set_ylim(-0.02, 1.02)
        ax.legend(loc="upper left", fontsize=8)
    which = "the goal 'key'" if len(keys) <= 1 else "a key (of any colour)"
    ax.set(title=f"(b) Success ratio for reaching {which}", xlabel="environment steps",
           ylabel="ratio")
    return _save(fig, path)


def plot_goals(scalars: Scalars, bins: int, phase2: float | None, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    names = chosen_goals(scalars)
    if not names:
        _no_data(top, "goals")
        _no_data(bottom, "goals")
    else:
        edges = bin_edges([scalars.series[CHOSEN + name].step for name in names], bins)
        for name in names:
            step, chosen, reached = goal_counts(scalars, name)
            centres, ratio = binned_ratio(step, reached, chosen, edges)
            top.plot(centres, 100 * ratio, marker=".", linewidth=1.5, label=name)
            total = choices_per_row(scalars, scalars.series[CHOSEN + name])
            centres, share = binned_ratio(step, chosen, total, edges)
            bottom.plot(centres, 100 * share, linewidth=1.5, label=name)
        for ax in (top, bottom):
            _mark_phase(ax, phase2)
            ax.set_ylim(-2, 102)
        top.legend(loc="upper left", fontsize=7, ncol=2)
    top.set(title="(c) Success % of the goals over time", ylabel="reached / chosen, %")
    bottom.set(title="Share of the meta-controller's choices", xlabel="environment steps",
               ylabel="% of goals chosen")
    return _save(fig, path)


def plot_learner(scalars: Scalars, bins: int, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, figure, title, ylabel in (
            (axes[0, 0], "loss", "TD loss", "loss"),
            (axes[0, 1], "mean_q", "mean Q", "Q of the chosen action or goal")):
        drawn = False
        for net, colour in NETWORK_COLOURS:
            series = scalars.get(f"{net}/{figure}")
            if series is None or not len(series):
                continue
            ax.plot(series.step, series.value, color=colour, alpha=0.25, linewidth=0.8)
            centres, means = binned_mean(series, bin_edges([series.step], bins))
            ax.plot(centres, means, color=colour, linewidth=2, label=net)
            drawn = True
        if drawn:
            if figure == "loss" and all(s is None or not len(s) or s.value.min() > 0 for s in (
                    scalars.get(f"{net}/loss") for net, _ in NETWORK_COLOURS)):
                ax.set_yscale("log")
            ax.legend(fontsize=8)
        else:
            _no_data(ax, "updates")
        ax.set(title=f"{title} (Q1 controller, Q2 meta; q: flat DQN)",
               xlabel="updates of that network", ylabel=ylabel)
    rate = scalars.get("learner/updates_per_s")
    ax = axes[1, 0]
    if rate is None or not len(rate):
        _no_data(ax, "learner rates")
    else:
        start = min(float(s.wall_time.min()) for s in scalars.series.values() if len(s))
        ax.plot((rate.wall_time - start) / 60.0, rate.value, color="tab:green")
    ax.set(title="learner updates per second (all networks)", xlabel="minutes into the run",
           ylabel="updates/s")
    lag = scalars.get("actors/param_lag")
    ax = axes[1, 1]
    if lag is None or not len(lag):
        _no_data(ax, "actor reports")
    else:
        ax.plot(lag.step, lag.value, color="tab:purple", alpha=0.3, linewidth=0.8)
        centres, means = binned_mean(lag, bin_edges([lag.step], bins))
        ax.plot(centres, means, color="tab:purple", linewidth=2)
    ax.set(title="actors' parameter lag (versions behind the learner)",
           xlabel="environment steps", ylabel="versions")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def default_out(run_dir: str | Path) -> Path:
    """RUN_DIR/plots, or plots/ beside a CSV given directly."""
    path = Path(run_dir)
    return path.parent / "plots" if path.is_file() else path / "plots"


def write_plots(scalars: Scalars, folder: str | Path, bins: int = 40) -> list[Path]:
    """The four PNGs of a run's metrics in folder; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    phase2 = joint_training_start(scalars)
    reward, key, goals, learner = (folder / name for name in FIGURES)
    return [plot_reward(scalars, bins, phase2, reward), plot_key(scalars, bins, phase2, key),
            plot_goals(scalars, bins, phase2, goals), plot_learner(scalars, bins, learner)]


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.bins <= 10_000:
        raise BadInput(f"--bins must lie in [1, 10000], got {args.bins}")
    scalars_path = metrics_file(args.run_dir)
    scalars = read_scalars(scalars_path)
    paths = write_plots(scalars, args.out or default_out(args.run_dir), args.bins)
    if scalars.skipped:
        print(f"hdqn plot: left out {scalars.skipped} malformed row(s) of {scalars_path}",
              file=sys.stderr)
    rows = sum(len(series) for series in scalars.series.values())
    print(f"{scalars_path}: {rows} rows of {len(scalars.series)} tags")
    for path in paths:
        print(path)
    return 0
