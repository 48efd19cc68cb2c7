"""Environment throughput: MontezumaEnv (preprocessing + detection) against raw ALE steps.

Both run the same random actions, in alternating rounds in this one process, so that machine
load hits both alike. "raw ALE" is the bare emulator: `ale.act` frameskip times per step and
a game reset at game over, no screen read. The wrapper does everything an actor's environment
does: the ALE step, the grayscale screen, the 84x84 area resize and the frame stack, the RGB
screen, agent and skull tracking, life, room and reward events, and a reset at each life lost.
The target: wrapper steps/s at least 0.6 of raw ALE steps/s.

Run: .venv/bin/python bench/bench_env.py [--steps 3000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from hdqn.common.config import MontezumaConfig
from hdqn.common.domains.montezuma.env import make_atari, make_montezuma_env

TARGET_RATIO = 0.6
BLOCK_STEPS = 100


def raw_ale_seconds(atari, actions: np.ndarray, frameskip: int) -> float:
    ale = atari.ale
    action_set = ale.getLegalActionSet()
    start = time.perf_counter()
    for action in actions:
        ale_action = action_set[action]
        for _ in range(frameskip):
            ale.act(ale_action)
        if ale.game_over():
            ale.reset_game()
    return time.perf_counter() - start


def wrapper_seconds(env, actions: np.ndarray) -> tuple[float, int]:
    resets = 0
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            env.reset()
            resets += 1
    return time.perf_counter() - start, resets


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="agent steps per round and side")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be at least 1")
    cfg = MontezumaConfig()
    rng = np.random.default_rng(args.seed)
    atari = make_atari(cfg)
    atari.reset(seed=args.seed)
    env = make_montezuma_env(cfg, seed=args.seed)
    env.reset()
    raw_rates, env_rates, ratios, resets = [], [], [], 0
    try:
        for round_index in range(args.rounds):
            raw_s = env_s = 0.0
            steps = round_resets = 0
            # Short alternating blocks: a load change on the machine hits both sides alike.
            while steps < args.steps:
                actions = rng.integers(0, env.action_space.n,
                                       size=min(BLOCK_STEPS, args.steps - steps))
                raw_s += raw_ale_seconds(atari, actions, cfg.frameskip)
                seconds, block_resets = wrapper_seconds(env, actions)
                env_s += seconds
                round_resets += block_resets
                steps += len(actions)
            raw, wrapped = steps / raw_s, steps / env_s
            raw_rates.append(raw)
            env_rates.append(wrapped)
            ratios.append(wrapped / raw)
            resets += round_resets
            print(f"round {round_index + 1}: raw ALE {raw:8.0f} steps/s   MontezumaEnv "
                  f"{wrapped:8.0f} steps/s   ratio {wrapped / raw:.3f}   ({round_resets} resets)")
    finally:
        atari.close()
        env.close()
    ratio = statistics.median(ratios)
    verdict = "PASS" if ratio >= TARGET_RATIO else "FAIL"
    print(f"median: raw ALE {statistics.median(raw_rates):.0f} steps/s, MontezumaEnv "
          f"{statistics.median(env_rates):.0f} steps/s (frameskip {cfg.frameskip}, "
          f"{resets} resets in all)")
    print(f"ratio {ratio:.3f} (target >= {TARGET_RATIO}): {verdict}")
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
