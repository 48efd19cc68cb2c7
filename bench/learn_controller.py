"""Does the controller learn? Phase 1 on Montezuma's Revenge, then the learned controller
against a uniformly random one, goal by goal, from the same start state, at three points of
the run, with 95% intervals, so that "untrained" and "learned" can be told apart.

1. Training: `hdqn train` (router, replay server, learner, one actor: the real processes) in
   phase 1 only (epsilon2 held at 1: goals drawn at random, the controller learning to reach
   them from intrinsic reward, epsilon1 adapting per goal) for `--minutes`, paced at
   Algorithm 1's cadence (`replay.pacing = cadence`, the default: 8 samples per env step).
   The paper's hyper-parameters, but D1 of 200,000 (the authors' code) so that it fits beside
   the rest, and the controller pre-trained alone (`learner.pretrain_controller_only`, the
   paper's phase 1). The newest checkpoint is kept at each of `--at` (default a third, two
   thirds and the end of the run).
2. Evaluation of each kept checkpoint, for every goal: `--attempts` options from the game's
   start state (every episode of Montezuma's Revenge begins there), each ending when the critic
   says the goal is reached, a life is lost, or after `--max-steps` steps; the learned
   controller acts epsilon-greedily with epsilon1 0.05, the random one uniformly, attempts
   batched across `--envs` environments. Per goal: successes with Wilson 95% intervals; a goal
   counts as above random only when the two intervals do not overlap; the greedy action at the
   start state and the gap between its Q and the next best.

It prints one table per checkpoint and writes <run-dir>/controller_success.json and
controller_success.png (the last checkpoint against random).

Run: .venv/bin/python -m bench.learn_controller [--minutes 45] [--attempts 100]
     .venv/bin/python -m bench.learn_controller --evaluate-only runs/learn-controller
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hdqn.actors.evaluate import load_agent
from hdqn.common.agents.hdqn import HierarchicalQ
from hdqn.common.model.checkpoint import latest_checkpoint
from hdqn.common.model.networks import prepare_torch

TRAINING = (
    "exploration.phase1_steps=1000000000",  # phase 1 for the whole run
    "learner.pretrain_controller_only=true",
    "replay.d1_capacity=200000", "replay.d1_min_size=20000",
    "replay.snapshot_interval_s=0", "learner.checkpoint_every_s=60",
)
LEARNED_EPSILON = 0.05
Z95 = 1.959964


def wilson(successes: int, attempts: int) -> tuple[float, float]:
    """The Wilson score interval of a success rate, 95%."""
    if attempts == 0:
        return 0.0, 1.0
    rate = successes / attempts
    denominator = 1 + Z95**2 / attempts
    centre = (rate + Z95**2 / (2 * attempts)) / denominator
    half = Z95 * math.sqrt(rate * (1 - rate) / attempts + Z95**2 / (4 * attempts**2)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def train(run_dir: Path, minutes: float, keep_at: list[float], extra: list[str]) -> list[Path]:
    """Run phase 1; copy the newest checkpoint at each of `keep_at` minutes and at the end."""
    log = run_dir / "train.log"
    kept_dir = run_dir / "kept"
    kept_dir.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "hdqn.common.cli", "train", "--run", "learn-controller",
               "--run-dir", str(run_dir), "--duration", str(minutes * 60),
               *[part for item in (*TRAINING, *extra) for part in ("--set", item)]]
    print(f"training {minutes:g} minutes in phase 1; log {log}", flush=True)
    kept = []
    started = time.monotonic()
    with open(log, "w") as handle:
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)
        try:
            for mark in sorted(keep_at):
                while process.poll() is None and time.monotonic() - started < mark * 60:
                    time.sleep(5)
                newest = latest_checkpoint(run_dir / "checkpoints")
                if process.poll() is None and newest is not None:
                    kept.append(Path(shutil.copy2(newest, kept_dir / f"at-{mark:g}min.pt")))
                    print(f"kept {newest.name} at {mark:g} min", flush=True)
            code = process.wait(timeout=minutes * 60 + 600)
        finally:
            if process.poll() is None:
                process.kill()
    if code:
        sys.exit(f"hdqn train exited with {code}; see {log}")
    last = [line for line in log.read_text().splitlines() if "env steps" in line][-1:]
    print(last[0] if last else "", flush=True)
    final = latest_checkpoint(run_dir / "checkpoints")
    kept.append(Path(shutil.copy2(final, kept_dir / f"at-{minutes:g}min.pt")))
    return kept


def attempts_towards(domain, q: HierarchicalQ | None, goal: int, attempts: int, max_steps: int,
                     envs: list, seed: int) -> int:
    """Successes of `attempts` options towards `goal` from the start state, `len(envs)` at a
    time; `q` None plays uniformly at random."""
    rng = np.random.default_rng(seed)
    n_actions = domain.shapes.n_actions
    successes = done_attempts = 0
    while done_attempts < attempts:
        batch = envs[:min(len(envs), attempts - done_attempts)]
        critics = [domain.make_critic() for _ in batch]
        states = []
        for env, critic in zip(batch, critics, strict=True):
            state, info = env.reset()
            critic.reset(info)
            states.append(state)
        live = list(range(len(batch)))
        for _ in range(max_steps):
            if not live:
                break
            actions = rng.integers(n_actions, size=len(live))
            if q is not None:
                greedy = q.action_values([states[i] for i in live],
                                         np.full(len(live), goal)).argmax(axis=1)
                actions = np.where(rng.random(len(live)) < LEARNED_EPSILON, actions, greedy)
            still = []
            for index, action in zip(live, actions, strict=True):
                state, _, terminated, truncated, info = batch[index].step(int(action))
                states[index] = state
                if critics[index].assess(goal, info, terminated).reached:
                    successes += 1
                elif not (terminated or truncated):
                    still.append(index)
            live = still
        done_attempts += len(batch)
    return successes


def start_state_values(domain, q: HierarchicalQ, env) -> list[dict]:
    """Per goal: the greedy action at the start state and its Q's lead over the next best."""
    state, _ = env.reset()
    values = q.action_values([state] * domain.n_goals, np.arange(domain.n_goals))
    rows = []
    for goal in range(domain.n_goals):
        order = np.argsort(values[goal])[::-1]
        rows.append({"greedy_action": int(order[0]),
                     "q": float(values[goal][order[0]]),
                     "gap": float(values[goal][order[0]] - values[goal][order[1]])})
    return rows


def evaluate(checkpoints: list[Path], attempts: int, max_steps: int, seed: int,
             n_envs: int) -> dict:
    prepare_torch(1)
    first = load_agent(checkpoints[0])
    domain = first.domain
    envs = [domain.make_env(seed + i) for i in range(n_envs)]
    results: dict = {"attempts": attempts, "max_steps": max_steps, "epsilon1": LEARNED_EPSILON,
                     "seed": seed, "random": {}, "checkpoints": []}
    try:
        with torch.no_grad():
            for goal, name in enumerate(domain.goal_names):
                results["random"][name] = attempts_towards(domain, None, goal, attempts,
                                                           max_steps, envs, seed + goal)
            for path in checkpoints:
                agent = load_agent(path)
                q = HierarchicalQ(domain, agent.networks)
                start = start_state_values(domain, q, envs[0])
                rows = []
                for goal, name in enumerate(domain.goal_names):
                    learned = attempts_towards(domain, q, goal, attempts, max_steps, envs,
                                               seed + goal)
                    random_ = results["random"][name]
                    low, high = wilson(learned, attempts)
                    r_low, r_high = wilson(random_, attempts)
                    rows.append({"goal": name, "learned": learned, "random": random_,
                                 "learned_interval": [round(low, 3), round(high, 3)],
                                 "random_interval": [round(r_low, 3), round(r_high, 3)],
                                 "above_random": low > r_high, "below_random": high < r_low,
                                 **start[goal]})
                counters = agent.counters
                entry = {"checkpoint": str(path), "env_steps": counters.get("env_steps", 0),
                         "controller_updates": counters.get("controller_updates", 0),
                         "goals": rows}
                results["checkpoints"].append(entry)
                print_table(entry, attempts)
    finally:
        for env in envs:
            env.close()
    return results


def print_table(entry: dict, attempts: int) -> None:
    print(f"\n{Path(entry['checkpoint']).name}: {entry['env_steps']:,} env steps, "
          f"{entry['controller_updates']:,} controller updates, {attempts} attempts per goal")
    print(f"{'goal':<20} {'random':>17} {'learned':>17} {'verdict':>8} {'greedy a':>8} "
          f"{'Q gap':>8}")
    for row in entry["goals"]:
        verdict = "above" if row["above_random"] else "below" if row["below_random"] else "-"
        r_low, r_high = row["random_interval"]
        low, high = row["learned_interval"]
        print(f"{row['goal']:<20} {row['random'] / attempts:>5.0%} [{r_low:.2f},{r_high:.2f}] "
              f"{row['learned'] / attempts:>5.0%} [{low:.2f},{high:.2f}] {verdict:>8} "
              f"{row['greedy_action']:>8} {row['gap']:>8.4f}", flush=True)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    attempts = results["attempts"]
    names = list(results["random"])
    x = np.arange(len(names))
    checkpoints = results["checkpoints"]
    width = 0.8 / (len(checkpoints) + 1)
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.bar(x - 0.4 + width / 2, [results["random"][n] / attempts for n in names], width,
           label="random controller", color="0.6")
    for index, entry in enumerate(checkpoints, start=1):
        rates = [row["learned"] / attempts for row in entry["goals"]]
        errors = np.array([[rate - row["learned_interval"][0], row["learned_interval"][1] - rate]
                           for rate, row in zip(rates, entry["goals"], strict=True)]).T
        ax.bar(x - 0.4 + width * (index + 0.5), rates, width, yerr=errors, capsize=2,
               label=f"learned, {entry['env_steps']:,} env steps")
    ax.set_xticks(x, [name.replace("_", "\n") for name in names], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success from the start state")
    ax.set_title("Phase 1 on Montezuma's Revenge, paced at 8 samples per env step", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=45.0)
    parser.add_argument("--at", type=float, nargs="*",
                        help="minutes at which to keep a checkpoint (default a third and two "
                             "thirds of --minutes; the end is always kept)")
    parser.add_argument("--attempts", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=300, help="steps an attempt may take")
    parser.add_argument("--envs", type=int, default=25, help="attempts played side by side")
    parser.add_argument("--run-dir", default="runs/learn-controller")
    parser.add_argument("--evaluate-only", metavar="RUN_DIR",
                        help="skip training; evaluate this run's kept checkpoints")
    parser.add_argument("--seed", type=int, default=0, help="the evaluation's random streams")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="a further config override for training")
    args = parser.parse_args()
    if args.minutes <= 0 or args.attempts < 1 or args.max_steps < 1 or args.envs < 1:
        parser.error("--minutes, --attempts, --max-steps and --envs must be positive")
    run_dir = Path(args.evaluate_only or args.run_dir)
    started = time.monotonic()
    if args.evaluate_only:
        checkpoints = sorted((run_dir / "kept").glob("at-*min.pt"),
                             key=lambda p: float(p.stem[3:-3])) or [
            latest_checkpoint(run_dir / "checkpoints")]
    else:
        marks = args.at if args.at is not None else [args.minutes / 3, 2 * args.minutes / 3]
        checkpoints = train(run_dir, args.minutes, marks, args.overrides)
    results = evaluate(checkpoints, args.attempts, args.max_steps, args.seed, args.envs)
    (run_dir / "controller_success.json").write_text(json.dumps(results, indent=1))
    plot(results, run_dir / "controller_success.png")
    print(f"\nwrote {run_dir / 'controller_success.json'} and .png "
          f"({time.monotonic() - started:.0f} s in all)")


if __name__ == "__main__":
    main()
