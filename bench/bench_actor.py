"""Actor throughput: env steps/s of the real actor loop against raw ALE, in one run.

The actor loop is the one `hdqn actor` runs (environment with preprocessing and detection,
critic, batched inference of both networks, D1/D2 encoding), with every action and goal chosen
greedily so that every step pays for inference; only the Zenoh put is left out (see
bench_replay.py for the transport). Raw ALE is gymnasium's AtariEnv stepping random actions with
the same frameskip. One torch thread, as an actor runs.

The networks are seeded so that every run plays the same game. Greedy untrained networks play
degenerate games: with most seeds the agent stands still for ever (no episode ends, few changed
pixels: a flattering game) or jumps to its death at once. NETWORK_SEED gives a death about every
35 steps, each with its reset, D2 batch and meta-controller forward: twice as often as random
play's one in about 70, so if anything the figure is pessimistic. The output says how many
episodes were played.

The loop with --envs 8 runs twice: with the environments in the actor's process, and with
them in --env-workers processes (actor.env_workers), where two halves of the envs are pipelined:
one half steps while the other half's actions are inferred. Raw ALE runs in one process on one
core; the workers let the actor use a second.

The machine is shared, so the sides run in short alternating blocks (raw ALE, the loop with
--envs 1, with --envs 8, with --envs 8 in workers, again and again): a change of load hits all
alike. Each round gives one ratio per side against the raw ALE rate of that same round; the
verdict is the median over rounds.

    .venv/bin/python -m bench.bench_actor [--rounds 5] [--block-seconds 0.5] [--env-workers 1]
Target (issue 15): with --envs 8 in env workers, at least 0.55 of raw ALE steps/s (issue 5:
0.4 in one process).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from hdqn.actors.experience import ExperienceWriter
from hdqn.actors.policy import make_loop, make_networks
from hdqn.common.agents import agent_named
from hdqn.common.algo.exploration import AnnealedGoalEpsilon
from hdqn.common.algo.loop import HierarchicalLoop
from hdqn.common.config import Config
from hdqn.common.domains import make_domain
from hdqn.common.domains.montezuma.env import N_ACTIONS, make_atari
from hdqn.common.model.networks import prepare_torch
from hdqn.common.transport.messages import Sender

TARGET_RATIO = 0.55
NETWORK_SEED = 2
BLOCKS_PER_ROUND = 4


class RawAle:
    """gymnasium's AtariEnv, random actions, reset at episode end: the emulator's own rate."""

    def __init__(self, config: Config) -> None:
        self.atari = make_atari(config.montezuma)
        self.atari.reset(seed=0)
        self.rng = np.random.default_rng(0)

    def step(self) -> int:
        _, _, terminated, truncated, _ = self.atari.step(int(self.rng.integers(N_ACTIONS)))
        if terminated or truncated:
            self.atari.reset()
        return 1

    def close(self) -> None:
        self.atari.close()


class GreedyActorLoop:
    """The actor's loop over `n_envs` environments with epsilon 0 for both levels, stepped in
    `env_workers` processes (0: in this one)."""

    def __init__(self, config: Config, n_envs: int, env_workers: int = 0) -> None:
        domain = make_domain(config)
        torch.manual_seed(NETWORK_SEED)  # the same networks, so the same game, in every run
        self.encoded_bytes = 0
        writer = ExperienceWriter(Sender("bench", "actor", "bench"), n_envs,
                                  config.actor.segment_steps, self._publish)
        self.loop: HierarchicalLoop = make_loop(
            config, domain, make_networks(agent_named("hdqn"), domain), writer,
            lambda _step: 0.0, seed=0, n_envs=n_envs,
            epsilon1=AnnealedGoalEpsilon(lambda _step: 0.0), env_workers=env_workers)
        self.loop.run(max_steps=8 * n_envs)  # warm-up

    def _publish(self, table: str, payload: bytes) -> None:
        self.encoded_bytes += len(payload)

    def step(self) -> int:
        self.loop.step()
        return len(self.loop.envs)

    def close(self) -> None:
        self.loop.close()


def timed_block(step: Callable[[], int], seconds: float) -> tuple[int, float]:
    """(env steps, wall seconds) of stepping for about `seconds`."""
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        steps += step()
    return steps, time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--block-seconds", type=float, default=0.5,
                        help="length of one block of one side; a round is 4 blocks of each")
    parser.add_argument("--env-workers", type=int, default=1,
                        help="processes that step the --envs 8 environments of the last side")
    args = parser.parse_args()
    if args.rounds < 1 or args.block_seconds <= 0 or args.env_workers < 1:
        parser.error("--rounds and --env-workers must be at least 1, --block-seconds positive")
    prepare_torch(1)
    config = Config()
    sides = {"raw": RawAle(config), "envs1": GreedyActorLoop(config, 1),
             "envs8": GreedyActorLoop(config, 8),
             "workers8": GreedyActorLoop(config, 8, args.env_workers)}
    load_before = os.getloadavg()[0]
    ratios: dict[str, list[float]] = {"envs1": [], "envs8": [], "workers8": []}
    rates: dict[str, list[float]] = {name: [] for name in sides}
    try:
        for round_index in range(args.rounds):
            totals = {name: [0, 0.0] for name in sides}
            for _ in range(BLOCKS_PER_ROUND):
                for name, side in sides.items():
                    steps, seconds = timed_block(side.step, args.block_seconds)
                    totals[name][0] += steps
                    totals[name][1] += seconds
            round_rates = {name: steps / seconds for name, (steps, seconds) in totals.items()}
            for name, rate in round_rates.items():
                rates[name].append(rate)
            for name in ratios:
                ratios[name].append(round_rates[name] / round_rates["raw"])
            print(f"round {round_index + 1}: raw ALE {round_rates['raw']:6.0f}/s   "
                  f"--envs 1 {round_rates['envs1']:6.0f}/s ({ratios['envs1'][-1]:.2f})   "
                  f"--envs 8 {round_rates['envs8']:6.0f}/s ({ratios['envs8'][-1]:.2f})   "
                  f"workers {round_rates['workers8']:6.0f}/s ({ratios['workers8'][-1]:.2f})")
        encoded = sides["workers8"].encoded_bytes
        loop8 = sides["workers8"].loop
        episodes, steps8 = loop8.episodes_started - len(loop8.envs), loop8.total_steps
    finally:
        for side in sides.values():
            side.close()
    median = {name: statistics.median(values) for name, values in rates.items()}
    one, eight = statistics.median(ratios["envs1"]), statistics.median(ratios["envs8"])
    workers = statistics.median(ratios["workers8"])
    print(f"load average (1 min) before {load_before:.2f}, after {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores; medians over {args.rounds} rounds:")
    print(f"raw ALE (frameskip 4)        {median['raw']:8.0f} steps/s")
    print(f"actor loop, --envs 1         {median['envs1']:8.0f} steps/s   ratio {one:.2f}")
    print(f"actor loop, --envs 8         {median['envs8']:8.0f} steps/s   ratio {eight:.2f}")
    print(f"  in {args.env_workers} env workers        {median['workers8']:8.0f} steps/s   "
          f"ratio {workers:.2f}   (target >= {TARGET_RATIO}: "
          f"{'PASS' if workers >= TARGET_RATIO else 'FAIL'})")
    print(f"the --envs 8 loop in workers played {steps8} steps, {episodes} episodes ended "
          f"({steps8 / max(episodes, 1):.0f} steps each), {encoded / 2**20:.1f} MiB of D1/D2 "
          f"encoded")
    return 0 if workers >= TARGET_RATIO else 1


if __name__ == "__main__":
    raise SystemExit(main())
