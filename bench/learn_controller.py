"""Does the controller learn? Phase 1 on Montezuma's Revenge, then the learned controller
against a uniformly random one, goal by goal, from the same start state.

1. Training: `hdqn train` (router, replay server, learner, one actor: the real processes) in
   phase 1 only (epsilon2 held at 1: goals drawn at random, the controller learning to reach
   them from intrinsic reward, epsilon1 adapting per goal) for `--minutes`. The paper's
   hyper-parameters, but D1 of 200,000 (the authors' code) so that it fits beside the rest, and
   the controller pre-trained alone (`learner.pretrain_controller_only`, the paper's phase 1).
2. Evaluation, for every goal: `--attempts` options from the game's start state (every episode
   of Montezuma's Revenge begins there), each ending when the critic says the goal is reached,
   a life is lost, or after `--max-steps` steps; the learned controller acts epsilon-greedily
   with epsilon1 0.05, the random one uniformly. Both get the same random streams.

It prints goal / attempts / random success / learned success, and writes
<run-dir>/controller_success.png and controller_success.json.

Run: .venv/bin/python -m bench.learn_controller [--minutes 45] [--attempts 50]
     .venv/bin/python -m bench.learn_controller --evaluate-only runs/learn-controller
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from hdqn.actors.evaluate import load_agent
from hdqn.actors.policy import NetworkQ
from hdqn.common.algo.exploration import epsilon_greedy
from hdqn.common.model.networks import prepare_torch
from tests.conftest import hdqn_command

TRAINING = (
    "exploration.phase1_steps=1000000000",  # phase 1 for the whole run
    "learner.pretrain_controller_only=true",
    "replay.d1_capacity=200000", "replay.d1_min_size=20000",
    "replay.snapshot_interval_s=0", "learner.checkpoint_every_s=300",
)
LEARNED_EPSILON = 0.05


def train(run_dir: Path, minutes: float) -> None:
    log = run_dir / "train.log"
    run_dir.mkdir(parents=True, exist_ok=True)
    command = hdqn_command("train", "--run", "learn-controller", "--run-dir", str(run_dir),
                           "--duration", str(minutes * 60),
                           *[part for item in TRAINING for part in ("--set", item)])
    print(f"training {minutes:g} minutes in phase 1; log {log}", flush=True)
    with open(log, "w") as handle:
        process = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT,
                                 timeout=minutes * 60 + 600)
    if process.returncode:
        sys.exit(f"hdqn train exited with {process.returncode}; see {log}")
    last = [line for line in log.read_text().splitlines() if "env steps" in line][-1:]
    print(last[0] if last else "", flush=True)


def attempt(env, critic, q: NetworkQ | None, goal: int, max_steps: int,
            rng: np.random.Generator, n_actions: int) -> bool:
    """One option towards `goal` from the start state: reached before it ends?"""
    state, info = env.reset()
    critic.reset(info)
    for _ in range(max_steps):
        if q is None:
            action = int(rng.integers(n_actions))
        else:
            action = int(epsilon_greedy(rng, np.array([LEARNED_EPSILON]), n_actions,
                                        lambda _rows, s=state: q.action_values(
                                            [s], np.array([goal])))[0])
        state, _, terminated, truncated, info = env.step(action)
        verdict = critic.assess(goal, info, terminated)
        if verdict.reached:
            return True
        if terminated or truncated:
            return False
    return False


def evaluate(run_dir: Path, attempts: int, max_steps: int, seed: int) -> dict:
    agent = load_agent(run_dir)
    domain = agent.domain
    prepare_torch(1)
    q = NetworkQ(domain, agent.networks)
    env, critic = domain.make_env(seed), domain.make_critic()
    n_actions = domain.shapes.n_actions
    rows = []
    try:
        for goal, name in enumerate(domain.goal_names):
            successes = {}
            for label, player in (("random", None), ("learned", q)):
                rng = np.random.default_rng(seed + goal)
                successes[label] = sum(attempt(env, critic, player, goal, max_steps, rng,
                                               n_actions) for _ in range(attempts))
            rows.append({"goal": name, "attempts": attempts, **successes})
            print(f"  {name:<20} {attempts:>8} {successes['random'] / attempts:>8.0%} "
                  f"{successes['learned'] / attempts:>8.0%}", flush=True)
    finally:
        env.close()
    counters = agent.counters
    return {"checkpoint": str(agent.path), "env_steps": counters.get("env_steps", 0),
            "controller_updates": counters.get("controller_updates", 0),
            "max_steps": max_steps, "epsilon1": LEARNED_EPSILON, "goals": rows}


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [row["goal"] for row in results["goals"]]
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(8, 4))
    for offset, label, colour in ((-0.2, "random", "0.6"), (0.2, "learned", "tab:blue")):
        ax.bar(x + offset, [row[label] / row["attempts"] for row in results["goals"]], 0.4,
               label=f"{label} controller", color=colour)
    ax.set_xticks(x, [name.replace("_", "\n") for name in names], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success from the start state")
    ax.set_title(f"Phase 1 on Montezuma's Revenge: {results['env_steps']:,} env steps, "
                 f"{results['controller_updates']:,} controller updates", fontsize=10)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=45.0)
    parser.add_argument("--attempts", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=300, help="steps an attempt may take")
    parser.add_argument("--run-dir", default="runs/learn-controller")
    parser.add_argument("--evaluate-only", metavar="RUN_DIR",
                        help="skip training; evaluate this run's newest checkpoint")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.minutes <= 0 or args.attempts < 1 or args.max_steps < 1:
        parser.error("--minutes, --attempts and --max-steps must be positive")
    run_dir = Path(args.evaluate_only or args.run_dir)
    started = time.monotonic()
    if not args.evaluate_only:
        train(run_dir, args.minutes)
    print(f"{'goal':<22} {'attempts':>8} {'random':>8} {'learned':>8}")
    results = evaluate(run_dir, args.attempts, args.max_steps, args.seed)
    (run_dir / "controller_success.json").write_text(json.dumps(results, indent=1))
    plot(results, run_dir / "controller_success.png")
    print(f"{results['env_steps']:,} env steps, {results['controller_updates']:,} controller "
          f"updates; wrote {run_dir / 'controller_success.png'} "
          f"({time.monotonic() - started:.0f} s in all)")


if __name__ == "__main__":
    main()
