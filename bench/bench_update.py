"""The bare torch update: learner updates/s on minibatches already in memory.

No Zenoh, no replay server: a numpy batch shaped like a replay reply goes through the learner's
own `update` (validation, host-to-device copy, forward, backward, optimiser step, target
refresh). This is the limit the learner-over-Zenoh bench divides by; import `bare_update_rate`
from there (`bench/` is on sys.path when a bench script runs).

Run: .venv/bin/python bench/bench_update.py [--batch 32] [--seconds 5] [--threads N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hdqn.common.config import LearnerConfig
from hdqn.learner.dqn import ControllerLearner, DQNLearner, MetaLearner

N_GOALS = 6
NETWORKS = ("controller", "meta")


def goal_mask_table(n_goals: int = N_GOALS) -> np.ndarray:
    """One 12x12 box per goal, standing in for the Montezuma goal masks (same lookup cost)."""
    table = np.zeros((n_goals, 84, 84), dtype=np.uint8)
    for goal in range(n_goals):
        top, left = 10 + 10 * goal, 5 + 12 * goal
        table[goal, top:top + 12, left:left + 12] = 1
    return table


def random_batch(network: str, batch_size: int, seed: int = 0,
                 n_goals: int = N_GOALS) -> dict[str, np.ndarray]:
    """A batch with the keys and dtypes of a replay reply for D1 ('controller') or D2 ('meta')."""
    rng = np.random.default_rng(seed)
    s = rng.integers(0, 256, (batch_size, 4, 84, 84), dtype=np.uint8)
    s_next = rng.integers(0, 256, (batch_size, 4, 84, 84), dtype=np.uint8)
    goal = rng.integers(0, n_goals, batch_size)
    terminal = rng.random(batch_size) < 0.05
    if network == "controller":
        return {"s": s, "s_next": s_next, "goal": goal, "action": rng.integers(0, 18, batch_size),
                "reward": (rng.random(batch_size) < 0.1).astype(np.float32), "done": terminal}
    if network == "meta":
        return {"s0": s, "sN": s_next, "goal": goal,
                "F": rng.choice([0.0, 100.0], batch_size).astype(np.float32),
                "terminal": terminal, "steps": rng.integers(1, 100, batch_size)}
    raise ValueError(f"network must be one of {', '.join(NETWORKS)}, got {network!r}")


def make_learner(network: str, device: torch.device, config: LearnerConfig | None = None,
                 n_goals: int = N_GOALS) -> DQNLearner:
    config = config or LearnerConfig()
    if network == "controller":
        table = goal_mask_table(n_goals)
        return ControllerLearner(config, n_goals=n_goals, device=device,
                                 mask_builder=lambda ids: table[ids])
    if network == "meta":
        return MetaLearner(config, n_goals=n_goals, device=device)
    raise ValueError(f"network must be one of {', '.join(NETWORKS)}, got {network!r}")


def bare_update_rate(network: str, batch_size: int, device: str | torch.device = "cpu",
                     seconds: float = 3.0, warmup: int = 3, max_updates: int = 100_000,
                     config: LearnerConfig | None = None) -> float:
    """Updates/s of one learner on in-memory batches, timed over about `seconds`.

    Four distinct batches are cycled so nothing is cached between updates; each update copies
    its batch to the device as the real learner does. Bounded by max_updates as well as time.
    """
    device = torch.device(device)
    learner = make_learner(network, device, config)
    batches = [random_batch(network, batch_size, seed) for seed in range(4)]
    for index in range(warmup):
        learner.update(batches[index % 4])
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    updates = 0
    while updates < max_updates and time.perf_counter() - start < seconds:
        learner.update(batches[updates % 4])
        updates += 1
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seconds", type=float, default=5.0, help="timed per network")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(),
                        help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"bare torch update on the CPU, batch {args.batch}, {args.threads} torch thread(s), "
          f"torch {torch.__version__}")
    for network in NETWORKS:
        rate = bare_update_rate(network, args.batch, "cpu", seconds=args.seconds)
        print(f"  {network:<10} {rate:8.1f} updates/s  ({1000 / rate:6.1f} ms an update)")


if __name__ == "__main__":
    main()
