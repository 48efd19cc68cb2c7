"""The bare torch update: learner updates/s on minibatches already in memory.

No Zenoh, no replay server: a batch as the codec decodes it (the tests' own builders) goes
through the learner's own `update` (host-to-device copy, stacks rebuilt from the frames,
forward, backward, optimiser step, target refresh). This is the limit the learner-over-Zenoh
bench divides by.

Run: .venv/bin/python -m bench.bench_update [--batch 32] [--seconds 5] [--threads N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from hdqn.common.agents import agent_named
from hdqn.common.config import LearnerConfig, load_config
from hdqn.common.domains import make_domain
from hdqn.common.harness.synthetic_messages import d1_batch, d2_batch
from hdqn.common.model.networks import prepare_torch
from hdqn.common.transport.messages import D1Batch, D2Batch
from hdqn.learner.dqn import UpdateStep, make_learners

NETWORKS = ("controller", "meta")


def random_batch(network: str, batch_size: int, seed: int = 0) -> D1Batch | D2Batch:
    """A batch like a replay reply for D1 ('controller') or D2 ('meta')."""
    rng = np.random.default_rng(seed)
    return d1_batch(rng, batch_size) if network == "controller" else d2_batch(rng, batch_size)


def make_learner(network: str, device: torch.device,
                 config: LearnerConfig | None = None) -> UpdateStep:
    """One of h-DQN's learners on Montezuma's networks."""
    settings = load_config()
    return make_learners(agent_named("hdqn"), config or settings.learner, make_domain(settings),
                         device)[network]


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
    prepare_torch(args.threads)
    print(f"bare torch update on the CPU, batch {args.batch}, {args.threads} torch thread(s), "
          f"torch {torch.__version__}")
    for network in NETWORKS:
        rate = bare_update_rate(network, args.batch, "cpu", seconds=args.seconds)
        print(f"  {network:<10} {rate:8.1f} updates/s  ({1000 / rate:6.1f} ms an update)")


if __name__ == "__main__":
    main()
