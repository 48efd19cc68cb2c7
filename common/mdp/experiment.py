"""`hdqn mdp`: the paper's first experiment, h-DQN against Q-learning over many seeds.

Prints a table (mean and spread over seeds of the average extrinsic reward per episode over the
last `eval_window` episodes), the exact optimum by value iteration beside the learned h-DQN
policy's greedy reward, and writes the paper's Figures 3 and 4 as PNGs plus every number as
JSON into the results folder.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from hdqn.common.config import MdpConfig
from hdqn.common.mdp.env import optimal_value
from hdqn.common.mdp.tabular import VISIT_STATES, RunResult, run_hdqn, run_q_learning

METHODS = {"h-DQN": run_hdqn, "Q-learning": run_q_learning}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hdqn.common.cli import add_config_arguments

    add_config_arguments(parser)
    parser.add_argument("--out", help="results folder (default: mdp.results_dir)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def _job(args: tuple[str, MdpConfig, int, int]) -> tuple[str, int, RunResult]:
    method, cfg, index, seed = args
    result, _ = METHODS[method](cfg, seed)
    return method, index, result


def run_experiment(cfg: MdpConfig, first_seed: int = 0,
                   progress: bool = True) -> dict[str, list[RunResult]]:
    """Every method on seeds first_seed .. first_seed + cfg.seeds - 1; the same seeds give the
    same numbers."""
    from tqdm import tqdm

    jobs = [(method, cfg, index, first_seed + index) for index in range(cfg.seeds)
            for method in METHODS]
    results: dict[str, list[RunResult | None]] = {m: [None] * cfg.seeds for m in METHODS}
    bar = tqdm(total=len(jobs), desc="mdp runs", unit="run", disable=not progress,
               file=sys.stderr)
    if cfg.workers > 1:
        context = multiprocessing.get_context("spawn")
        with context.Pool(cfg.workers) as pool:
            for method, index, result in pool.imap_unordered(_job, jobs):
                results[method][index] = result
                bar.update()
    else:
        for job in jobs:
            method, index, result = _job(job)
            results[method][index] = result
            bar.update()
    bar.close()
    return results  # type: ignore[return-value]


def summarise(cfg: MdpConfig, results: dict[str, list[RunResult]], first_seed: int = 0) -> dict:
    optimum, _ = optimal_value()
    summary: dict = {"config": asdict(cfg), "seeds": list(range(first_seed,
                                                               first_seed + cfg.seeds)),
                     "optimum": optimum, "methods": {}}
    for method, runs in results.items():
        final = np.array([r.episode_rewards[-cfg.eval_window:].mean() for r in runs])
        greedy = np.array([r.greedy_reward for r in runs])
        summary["methods"][method] = {
            "final_reward_mean": float(final.mean()),
            "final_reward_std": float(final.std()),
            "final_reward_min": float(final.min()),
            "final_reward_max": float(final.max()),
            "final_reward_per_seed": final.tolist(),
            "greedy_reward_mean": float(greedy.mean()),
            "greedy_reward_per_seed": greedy.tolist(),
            "steps_per_seed": [int(r.steps) for r in runs],
            "reward_curve": _blocks(np.mean([r.episode_rewards for r in runs], axis=0),
                                    cfg.eval_window).tolist(),
            "visits_curve": {f"s{state + 1}": _blocks(
                np.mean([r.visits[:, i] for r in runs], axis=0), cfg.eval_window).tolist()
                for i, state in enumerate(VISIT_STATES)},
        }
    return summary


def _blocks(series: np.ndarray, width: int) -> np.ndarray:
    """Means over consecutive blocks of `width` episodes (the paper's per-1000 points)."""
    usable = len(series) // width * width
    return series[:usable].reshape(-1, width).mean(axis=1)


def format_table(summary: dict, eval_window: int) -> str:
    lines = [f"{'method':<12} {'reward, last ' + str(eval_window) + ' episodes':>34}"
             f" {'greedy policy':>14}",
             f"{'':<12} {'mean':>10} {'std':>8} {'min':>7} {'max':>7} {'mean':>14}"]
    for method, row in summary["methods"].items():
        lines.append(f"{method:<12} {row['final_reward_mean']:>10.4f} "
                     f"{row['final_reward_std']:>8.4f} {row['final_reward_min']:>7.4f} "
                     f"{row['final_reward_max']:>7.4f} {row['greedy_reward_mean']:>14.4f}")
    lines.append(f"{'optimum':<12} {'':>34} {summary['optimum']:>14.4f}")
    return "\n".join(lines)


def write_plots(summary: dict, eval_window: int, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, row in summary["methods"].items():
        curve = np.array(row["reward_curve"])
        ax.plot(np.arange(1, len(curve) + 1), curve, label=method)
    ax.axhline(summary["optimum"], color="grey", linestyle=":", label="optimum")
    ax.set_xlabel(f"episodes (x{eval_window})")
    ax.set_ylabel("average extrinsic reward per episode")
    ax.set_title("Six-state process: h-DQN vs Q-learning (cf. paper Fig. 3)")
    ax.legend()
    fig.tight_layout()
    paths.append(out / "reward.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for state, curve in summary["methods"]["h-DQN"]["visits_curve"].items():
        ax.plot(np.arange(1, len(curve) + 1), curve, label=state)
    ax.set_xlabel(f"episodes (x{eval_window})")
    ax.set_ylabel(f"visits per episode (mean of each {eval_window})")
    ax.set_title("h-DQN: visits to s3..s6 (cf. paper Fig. 4)")
    ax.legend()
    fig.tight_layout()
    paths.append(out / "visits.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def run(args: argparse.Namespace) -> int:
    from hdqn.common.cli import config_from_args

    config = config_from_args(args)
    cfg = config.mdp
    out = Path(args.out or cfg.results_dir)
    out.mkdir(parents=True, exist_ok=True)
    first_seed = config.run.seed
    print(f"six-state process: seeds {first_seed}..{first_seed + cfg.seeds - 1} x "
          f"{cfg.episodes} episodes, learning rate {cfg.learning_rate}, gamma {cfg.gamma}, "
          f"epsilon {cfg.epsilon_start} -> {cfg.epsilon_end} over {cfg.anneal_steps} steps "
          "(both methods)")
    started = time.monotonic()
    results = run_experiment(cfg, first_seed)
    summary = summarise(cfg, results, first_seed)
    summary["seconds"] = round(time.monotonic() - started, 2)
    print(format_table(summary, cfg.eval_window))
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    written = [out / "results.json"]
    if not args.no_plots:
        written += write_plots(summary, cfg.eval_window, out)
    print(f"{summary['seconds']:.1f} s; wrote {', '.join(str(p) for p in written)}")
    return 0
