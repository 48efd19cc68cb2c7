"""h-DQN against flat DQN on a MiniGrid task, through the processes `hdqn train` starts.

For every method (h-DQN, `--agent dqn`) and seed: `hdqn train --domain minigrid` (router, replay
server, learner, one actor) runs until the same env-step budget, then its newest checkpoint
plays 100 episodes greedily (epsilon 0 at both levels, each episode of a new layout, the
task's own step limit). The table gives method, env, seed, env steps, greedy success (share of
episodes that solve the task: DoorKey's and MultiRoom's goal square reached, Unlock's door
opened, the box or ball picked up in UnlockPickup, BlockedUnlockPickup and KeyCorridor) and
mean extrinsic return; the learning curves (the share of training episodes that solved it, by
env steps, with exploration) go to <out>/learn_minigrid.png, every number to
<out>/learn_minigrid.json. Any task of the supported families runs; one without a budget here
needs --steps. Every method of ours runs with the task's SETTINGS (or its family's,
FAMILY_SETTINGS); flat DQN also with the discount that did best for it where one did better
than the default (METHOD_SETTINGS), so that it is not a weak baseline.

`--methods ... sb3-ppo sb3-dqn` adds Stable-Baselines3's PPO and DQN as rows of the same table
(bench/sb3_minigrid.py: the RL Zoo's settings, the same budget, seeds and greedy evaluation;
`pip install -e '.[bench]'` first).

Run: .venv/bin/python -m bench.learn_minigrid [--env MiniGrid-DoorKey-6x6-v0] [--seeds 0 1 2]
     .venv/bin/python -m bench.learn_minigrid --env MiniGrid-UnlockPickup-v0 --seeds 100 101 102
     .venv/bin/python -m bench.learn_minigrid --env MiniGrid-DoorKey-8x8-v0 --seeds 100 101 102 \\
         --baseline-seeds 1 --jobs 2      # flat DQN on seed 100 only; two runs at a time
     .venv/bin/python -m bench.learn_minigrid --quick      # 5x5, one seed each, a few minutes
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from hdqn.actors.evaluate import load_agent, play
from hdqn.common.agents import agent_named
from hdqn.common.config import minigrid_family, minigrid_tasks
from hdqn.common.domains.minigrid.families import FAMILIES
from hdqn.common.harness.local_processes import hdqn_command
from hdqn.common.model.networks import prepare_torch

METHODS = ("hdqn", "dqn")
SB3_METHODS = ("sb3-ppo", "sb3-dqn")  # pip install -e '.[bench]'; bench/sb3_minigrid.py
BUDGETS = {"MiniGrid-DoorKey-5x5-v0": 60_000, "MiniGrid-DoorKey-6x6-v0": 160_000,
           "MiniGrid-DoorKey-8x8-v0": 400_000, "MiniGrid-DoorKey-16x16-v0": 2_000_000,
           "MiniGrid-KeyCorridorS3R1-v0": 100_000, "MiniGrid-KeyCorridorS3R2-v0": 860_000,
           "MiniGrid-UnlockPickup-v0": 300_000,
           "MiniGrid-BlockedUnlockPickup-v0": 300_000}
# Per task, before --set: the settings a task runs with here (every method alike).
# The egocentric view: on 8x8 the grid from above failed every variant tried (docs/experiments.md).
# KeyCorridorS3R1 (7 x 3): exploration annealed over 30k env steps, the test profile's schedule,
# which solved it once on seed 0 (a pipeline check at 68k env steps, greedy 30 of 30).
SHORT_SCHEDULE = ["exploration.phase1_steps=5000", "exploration.anneal_steps=30000",
                  "exploration.epsilon1_anneal_steps=30000", "exploration.dqn_anneal_steps=30000"]
# UnlockPickup (11 x 6): the egocentric view cropped to 11 x 11 and only the goals within reach
# (the box once its door is open); chosen on seed 0 (0.99 greedy at 300k), where the grid from
# above never took the box and, cropped, every goal offered opened the door a quarter as often.
# BlockedUnlockPickup (the same room and box, a ball before the door) takes them untuned.
UNLOCK_PICKUP = ["minigrid.view=egocentric", "minigrid.view_side=11",
                 "minigrid.available=reachable"]
# DoorKey-16x16: the egocentric view cropped to 15 x 15 (8x8's whole view, so 8x8's input and
# network) at 8 samples per env step (8x8's cheaper ratio): 2M env steps take about 2 hours on
# 2 cores, where the whole 31 x 31 view would take about 7. Exploration scaled to its episodes
# of up to 2,560 steps: with the 8x8 schedule (over in 100k env steps) seed 100 played 0.00
# greedy at 2M, with this one 0.86 (one run each; docs/experiments.md).
LONG_SCHEDULE = ["exploration.phase1_steps=50000", "exploration.anneal_steps=500000",
                 "exploration.epsilon1_anneal_steps=1000000",
                 "exploration.dqn_anneal_steps=1000000"]
# KeyCorridorS3R2 (7 x 5): the drop goal and only the goals within reach (the ball once its door
# is open); with the MiniGrid schedule and neither, or reachable alone, no probe ever took the
# ball; with both, seed 100 took it in 64% of training episodes by 300k and 85% by 500k (chosen
# before a door's goal was reached only on its first opening; docs/experiments.md).
DROP_FIRST = ["minigrid.drop_goal=true", "minigrid.available=reachable"]
SETTINGS = {"MiniGrid-DoorKey-8x8-v0": ["minigrid.view=egocentric"],
            "MiniGrid-DoorKey-16x16-v0": ["minigrid.view=egocentric", "minigrid.view_side=15",
                                          "learner.updates_per_env_step=0.125", *LONG_SCHEDULE],
            "MiniGrid-KeyCorridorS3R1-v0": SHORT_SCHEDULE,
            "MiniGrid-KeyCorridorS3R2-v0": DROP_FIRST,
            "MiniGrid-UnlockPickup-v0": UNLOCK_PICKUP,
            "MiniGrid-BlockedUnlockPickup-v0": UNLOCK_PICKUP}
# A task without settings of its own takes its family's: every KeyCorridor keeps its ball behind
# a locked door, to be taken with the key put down, so its larger sizes start from S3R2's
# (untried beyond S3R2).
FAMILY_SETTINGS = {"KeyCorridor": DROP_FIRST}
# Per method and task, after the task's settings: flat DQN's discount and n-step returns where
# others did better. DoorKey-6x6: swept on seed 0 (1-step at 0.99, 0.95, 0.9, 0.8 gave 0.00,
# 0.14, 0.38, 0.00 greedy; 3-, 5- and 10-step at 0.9 0.01, 0.00, 0.00; 5-step at 0.99 0.37),
# the two best then on seeds 1 and 2, where 5-step at 0.99 did better (0.18 and 0.73 against
# 0.08 and 0.46; docs/experiments.md, "Why flat DQN ..."). KeyCorridorS3R1, as short a task,
# keeps 1-step at 0.9, which it was run with. DoorKey-8x8 takes 6x6's choice untuned: 5-step at
# 0.99 played 0.86 greedy on seed 100 (1-step: 0.11 and 0.63 at 0.99, 0.00 at 0.9) and 0.00 on
# 101. h-DQN keeps the paper's 0.99 for its meta-controller; its controller learns at 0.9.
METHOD_SETTINGS = {"dqn": {"MiniGrid-DoorKey-6x6-v0": ["learner.n_step=5"],
                           "MiniGrid-DoorKey-8x8-v0": ["learner.n_step=5"],
                           "MiniGrid-KeyCorridorS3R1-v0": ["learner.meta_gamma=0.9"]}}
EPISODES = 100
RUN_LIMIT_S = 3 * 3600


def task_settings(env_id: str) -> list[str]:
    """The settings `env_id` runs with here (every method alike), before --set."""
    return SETTINGS.get(env_id, FAMILY_SETTINGS.get(minigrid_family(env_id), []))


def train(env_id: str, method: str, seed: int, steps: int, run_dir: Path,
          settings: list[str]) -> float:
    """One run through `hdqn train`; returns its wall seconds. The env steps end it; the
    duration only bounds it (UnlockPickup's runs take about an hour two at a time)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    command = hdqn_command("train", "--domain", "minigrid", "--agent", method, "--run",
                           f"{method}-{seed}", "--run-dir", str(run_dir), "--port",
                           "0", "--steps", str(steps), "--duration", str(RUN_LIMIT_S),
                           "--set", f"minigrid.env_id={env_id}", "--set", f"run.seed={seed}",
                           *[part for item in settings for part in ("--set", item)])
    started = time.monotonic()
    with open(run_dir / "train.log", "w") as log:
        done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT,
                              timeout=RUN_LIMIT_S + 300)
    if done.returncode:
        sys.exit(f"hdqn train exited with {done.returncode}; see {run_dir / 'train.log'}")
    result = json.loads((run_dir / "train-result.json").read_text())
    if result["stopped_by"] != "steps":  # trained to a step count, never to a clock
        sys.exit(f"{run_dir}: the run stopped by {result['stopped_by']} at "
                 f"{result['env_steps']:,} of {steps:,} env steps")
    return time.monotonic() - started


def sb3_run(env_id: str, method: str, seed: int, steps: int, run_dir: Path) -> dict:
    """One Stable-Baselines3 baseline, in a process of its own: its sb3.json."""
    run_dir.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "bench.sb3_minigrid", "--method", method.removeprefix(
        "sb3-"), "--env", env_id, "--seed", str(seed), "--steps", str(steps), "--out",
        str(run_dir)]
    with open(run_dir / "train.log", "w") as log:
        done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, timeout=7200)
    if done.returncode:
        sys.exit(f"{method} exited with {done.returncode}; see {run_dir / 'train.log'} "
                 f"(it needs pip install -e '.[bench]')")
    return json.loads((run_dir / "sb3.json").read_text())


def greedy(run_dir: Path, seed: int, solved_by: str) -> tuple[float, float, int, dict]:
    """(greedy success, mean extrinsic return, env steps trained, goal use) of the newest
    checkpoint; an episode succeeds where the event `solved_by` happens. Goal use: the share
    of greedy episodes with each event (how far a policy that fails gets: the key picked up,
    the door opened); for h-DQN also the share of the greedy meta-controller's choices per
    goal, how many options a solved episode took, and the share of solved episodes that took
    one option (no subgoal)."""
    agent = load_agent(run_dir)
    prepare_torch(1)
    summaries = play(agent, EPISODES, epsilon=0.0, seed=10_000 + seed)
    solved = [s.events.get(solved_by, 0) > 0 for s in summaries]
    ret = np.mean([s.extrinsic_return for s in summaries])
    choices = [goal for s in summaries for goal in s.goals_chosen]
    names = agent.domain.goal_names
    options = [len(s.goals_chosen) for s, won in zip(summaries, solved, strict=True) if won]
    use = {"events": {event: float(np.mean([s.events.get(event, 0) > 0 for s in summaries]))
                      for event in agent.domain.events}}
    if agent_named(agent.config.run.agent).hierarchical:
        kinds = [agent.domain.family.goals[g].type for g in choices]
        use |= {"chosen": {names[g]: choices.count(g) / len(choices)
                           for g in sorted(set(choices))},
                "chosen_by_type": {kind: kinds.count(kind) / len(kinds)
                                   for kind in dict.fromkeys(kinds)},
                "options_per_solve": float(np.mean(options)) if options else None,
                "one_option_solves": float(np.mean([n == 1 for n in options]))
                if options else None}
    return float(np.mean(solved)), float(ret), int(agent.counters.get("env_steps", 0)), use


def curve(run_dir: Path, solved_by: str) -> tuple[list[float], list[float]]:
    """(env steps, share of training episodes that solved the task) from the metrics."""
    steps, values = [], []
    with open(run_dir / "metrics" / "scalars.csv") as handle:
        for row in csv.DictReader(handle):
            if row["tag"] == f"actors/{solved_by}":
                steps.append(float(row["step"]))
                values.append(float(row["value"]))
    return steps, values


def plot(runs: list[dict], path: Path, bins: int = 30) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colours = {"hdqn": "tab:blue", "dqn": "tab:orange", "sb3-ppo": "tab:green",
               "sb3-dqn": "tab:red"}
    top = max((max(run["curve"][0], default=0) for run in runs), default=1)
    edges = np.linspace(0, top, bins + 1)
    seen: collections.Counter[str] = collections.Counter()  # each seed its own line style
    for run in runs:
        style = ("-", "--", ":", "-.")[seen[run["method"]] % 4]
        seen[run["method"]] += 1
        steps, values = (np.asarray(v) for v in run["curve"])
        if not len(steps):
            continue
        which = np.clip(np.digitize(steps, edges) - 1, 0, bins - 1)
        means = [values[which == b].mean() if (which == b).any() else np.nan
                 for b in range(bins)]
        ax.plot((edges[:-1] + edges[1:]) / 2, means, color=colours[run["method"]], alpha=0.8,
                linestyle=style, label=f"{run['method']} seed {run['seed']}")
    ax.set(xlabel="environment steps", ylabel="training episodes solving the task",
           title=f"{runs[0]['env']}: training episodes (with exploration)", ylim=(-0.02, 1.02))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(run: dict) -> None:
    """A run's table row and its goal use, printed as soon as it ends."""
    print(f"{run['method']:<7} {run['env']:<26} {run['seed']:>4} {run['env_steps']:>10,} "
          f"{run['greedy_success']:>15.2f} {run['mean_return']:>12.3f} "
          f"{run['seconds'] / 60:>8.1f}", flush=True)
    use = run["goal_use"]
    if use:
        events = ", ".join(f"{event} {share:.0%}" for event, share in use["events"].items())
        print(f"        {run['method']} seed {run['seed']}: greedy episodes with each event: "
              f"{events}", flush=True)
    if "chosen" in use:
        chosen = ", ".join(f"{kind} {share:.0%}" for kind, share in use["chosen_by_type"].items())
        solves = "" if use["options_per_solve"] is None else (
            f"; a solved episode took {use['options_per_solve']:.1f} options, "
            f"{use['one_option_solves']:.0%} of them one")
        print(f"        hdqn seed {run['seed']}: greedy meta-controller chose, by type: "
              f"{chosen}{solves}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="MiniGrid-DoorKey-6x6-v0", metavar="ENV_ID",
                        choices=sorted(minigrid_tasks()),
                        help="a task of the supported families (default DoorKey-6x6)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="SEED",
                        help="run.seed of each run, e.g. --seeds 100 101 102 (default 0 1 2)")
    parser.add_argument("--steps", type=int, help="env steps per run (default: per env)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS),
                        choices=(*METHODS, *SB3_METHODS),
                        help="hdqn dqn (default); sb3-ppo sb3-dqn need the bench extra")
    parser.add_argument("--out", default="results/learn_minigrid")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.NAME=VALUE", help="passed to every run (repeatable)")
    parser.add_argument("--baseline-seeds", type=int, metavar="K",
                        help="the baselines (every method but hdqn) on the first K seeds "
                             "only (default: every seed)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="runs at a time, each learner on one thread (default 1: one "
                             "run at a time on every core)")
    parser.add_argument("--quick", action="store_true",
                        help="DoorKey-5x5, one seed per method: a few minutes")
    args = parser.parse_args()
    env_id = "MiniGrid-DoorKey-5x5-v0" if args.quick else args.env
    seeds = args.seeds[:1] if args.quick else args.seeds
    steps = args.steps or BUDGETS.get(env_id)
    if steps is None:
        parser.error(f"no default budget for {env_id}: give --steps")
    solved_by = FAMILIES[minigrid_family(env_id)].solved_by
    if args.jobs < 1 or (args.baseline_seeds is not None and args.baseline_seeds < 1):
        parser.error("--jobs and --baseline-seeds: at least 1")
    # Learners sharing the cores take one thread each: with a thread per core each, two
    # slowed each other about tenfold; one thread is as fast as two here.
    shared_box = ["learner.torch_threads=1"] if args.jobs > 1 else []
    settings = [*task_settings(env_id), *shared_box, *args.overrides]  # every method's;
    per_method = {m: METHOD_SETTINGS[m][env_id] for m in args.methods
                  if env_id in METHOD_SETTINGS.get(m, {})}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{env_id}: {', '.join(args.methods)}, seeds {' '.join(map(str, seeds))}, "
          f"{steps:,} env steps each, greedy success over {EPISODES} episodes; settings: "
          f"{' '.join(settings) or 'the defaults'}"
          + "".join(f"; {m} also {' '.join(v)}" for m, v in per_method.items())
          + (" (--set wins where they differ)" if per_method and args.overrides else ""),
          flush=True)
    print(f"{'method':<7} {'env':<26} {'seed':>4} {'env steps':>10} {'greedy success':>15} "
          f"{'mean return':>12} {'minutes':>8}", flush=True)
    started = time.monotonic()

    def one_run(seed: int, method: str) -> dict:
        run_dir = out / f"{method}-{seed}"
        if method in SB3_METHODS:
            done = sb3_run(env_id, method, seed, steps, run_dir)
            seconds, success, ret, trained = (done[k] for k in (
                "seconds", "greedy_success", "mean_return", "env_steps"))
            learned, use = tuple(done["curve"]), {}
        else:
            run_settings = [*task_settings(env_id), *per_method.get(method, []),
                            *shared_box, *args.overrides]
            seconds = train(env_id, method, seed, steps, run_dir, run_settings)
            success, ret, trained, use = greedy(run_dir, seed, solved_by)
            learned = curve(run_dir, solved_by)
        run = {"method": method, "env": env_id, "seed": seed, "env_steps": trained,
               "greedy_success": success, "mean_return": ret, "seconds": seconds,
               "curve": learned, "goal_use": use}
        report(run)
        return run

    # Each run is a process tree of its own; with --jobs N, N of them at a time, h-DQN's (the
    # longest) first so that the last round is not one long run alone.
    baseline_seeds = seeds[:args.baseline_seeds] if args.baseline_seeds else seeds
    jobs = [(seed, method) for seed in seeds for method in args.methods
            if method == "hdqn" or seed in baseline_seeds]
    jobs.sort(key=lambda job: job[1] != "hdqn")
    with ThreadPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(one_run, seed, method) for seed, method in jobs]
        try:
            runs = [future.result() for future in futures]
        except BaseException:  # a failed run ends the bench: the runs not started never start
            for future in futures:
                future.cancel()
            raise
    for method in args.methods:
        mine = [run["greedy_success"] for run in runs if run["method"] == method]
        print(f"{method}: greedy success {np.mean(mine):.2f} mean, {min(mine):.2f} worst seed")
    (out / "learn_minigrid.json").write_text(json.dumps(
        {"env": env_id, "steps": steps, "settings": settings, "method_settings": per_method,
         "runs": runs}, indent=1))
    plot(runs, out / "learn_minigrid.png")
    print(f"{(time.monotonic() - started) / 60:.1f} minutes in all; wrote "
          f"{out / 'learn_minigrid.png'} and {out / 'learn_minigrid.json'}")


if __name__ == "__main__":
    main()
