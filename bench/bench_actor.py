"""Actor throughput: env steps/s of the real actor loop against raw ALE, in one run.

The actor loop is the one `hdqn actor` runs (environment with preprocessing and detection,
critic, batched inference of both networks, D1/D2 encoding), with every action and goal chosen
greedily so that every step pays for inference; only the Zenoh put is left out (see
bench_replay.py for the transport). Raw ALE is gymnasium's AtariEnv stepping random actions with
the same frameskip. One torch thread, as an actor runs.

    .venv/bin/python bench/bench_actor.py [--seconds 5]
Target (issue 5): with --envs 8, at least 0.4 of raw ALE steps/s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hdqn.actors.experience import ExperienceWriter
from hdqn.actors.policy import montezuma_loop
from hdqn.common import wire
from hdqn.common.config import Config
from hdqn.common.goals import goal_set
from hdqn.common.hierarchy import AnnealedGoalEpsilon
from hdqn.common.montezuma import N_ACTIONS, make_atari
from hdqn.common.networks import ControllerQ, MetaQ

TARGET_RATIO = 0.4


def raw_ale_rate(config: Config, seconds: float) -> float:
    atari = make_atari(config.montezuma)
    rng = np.random.default_rng(0)
    atari.reset(seed=0)
    steps, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        _, _, terminated, truncated, _ = atari.step(int(rng.integers(N_ACTIONS)))
        steps += 1
        if terminated or truncated:
            atari.reset()
    rate = steps / (time.perf_counter() - started)
    atari.close()
    return rate


def actor_rate(config: Config, n_envs: int, seconds: float) -> tuple[float, int]:
    goals = goal_set(config.montezuma)
    controller = ControllerQ(N_ACTIONS).eval()
    meta = MetaQ(len(goals)).eval()
    sent = {"bytes": 0}

    def publish(table: str, payload: bytes) -> None:
        sent["bytes"] += len(payload)

    writer = ExperienceWriter(wire.Sender("bench", "actor", "bench"), wire.WireLimits(),
                              n_envs, config.actor.segment_steps, publish)
    loop = montezuma_loop(config, goals, controller, meta, writer, lambda _step: 0.0, seed=0,
                          n_envs=n_envs, epsilon1=AnnealedGoalEpsilon(lambda _step: 0.0))
    loop.run(max_steps=8 * n_envs)  # warm-up
    steps_before, started = loop.total_steps, time.perf_counter()
    while time.perf_counter() - started < seconds:
        loop.step()
    rate = (loop.total_steps - steps_before) / (time.perf_counter() - started)
    for env in loop.envs:
        env.close()
    return rate, sent["bytes"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = Config()
    raw = raw_ale_rate(config, args.seconds)
    one, _ = actor_rate(config, 1, args.seconds)
    eight, sent = actor_rate(config, 8, args.seconds)
    raw_after = raw_ale_rate(config, args.seconds)  # the machine is shared: bracket the runs
    raw = (raw + raw_after) / 2
    print(f"raw ALE (frameskip 4)        {raw:8.0f} steps/s")
    print(f"actor loop, --envs 1         {one:8.0f} steps/s   ratio {one / raw:.2f}")
    print(f"actor loop, --envs 8         {eight:8.0f} steps/s   ratio {eight / raw:.2f}   "
          f"(target >= {TARGET_RATIO}: {'PASS' if eight / raw >= TARGET_RATIO else 'FAIL'})")
    print(f"D1/D2 bytes encoded in the --envs 8 run: {sent / 2**20:.1f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
