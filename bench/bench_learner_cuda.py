"""The learner's update on CUDA and on the CPU: both networks, batch 32 and 256, float32 and
bfloat16 (autocast), with and without channels-last weights.

Each figure times the learner's own `update` on batches in memory (host-to-device copies of the
uint8 frames, stacks rebuilt on the device, forward, backward, optimiser step, target), cycling
four batches. The CPU figures are measured briefly in the same run; without CUDA it says so and
prints the CPU figures only, so the same command tells on a CPU machine what bfloat16 and
channels-last do there.

Run: .venv/bin/python -m bench.bench_learner_cuda [--seconds 5] [--cpu-seconds 2]
"""

from __future__ import annotations

import argparse
import itertools
import time

import torch

from bench.bench_update import NETWORKS, bare_update_rate
from hdqn.common.config import LearnerConfig
from hdqn.common.model.networks import prepare_torch

BATCH_SIZES = (32, 256)
PRECISIONS = ("float32", "bfloat16")
BUDGET_S = 240.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="CUDA timing per figure")
    parser.add_argument("--cpu-seconds", type=float, default=2.0, help="CPU timing per figure")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads(),
                        help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--cpu-batches", type=int, nargs="+", default=[32],
                        help="batch sizes timed on the CPU (256 is slow there)")
    args = parser.parse_args()
    cuda = torch.cuda.is_available()
    cells = list(itertools.product(NETWORKS, BATCH_SIZES, PRECISIONS, (False, True)))
    cpu_cells = [c for c in cells if c[1] in args.cpu_batches]
    planned = len(cpu_cells) * args.cpu_seconds + (len(cells) * args.seconds if cuda else 0)
    if planned > BUDGET_S:
        parser.error(f"these timings would take about {planned:.0f} s, over {BUDGET_S:.0f} s")
    prepare_torch(args.threads)
    if cuda:
        torch.backends.cudnn.benchmark = True  # fixed input shapes: pick the fastest kernels
        print(f"CUDA device: {torch.cuda.get_device_name(0)}, torch {torch.__version__}")
    else:
        print(f"CUDA: not available (torch {torch.__version__}); CPU figures only")
    print(f"CPU: {args.threads} torch thread(s)")
    started = time.perf_counter()
    print(f"{'network':<11}{'batch':>6}{'precision':>10}{'layout':>14}{'CPU upd/s':>11}"
          + (f"{'CUDA upd/s':>12}{'CUDA samples/s':>16}" if cuda else ""))
    for network, batch, precision, channels_last in cells:
        config = LearnerConfig(precision=precision, channels_last=channels_last)
        line = (f"{network:<11}{batch:>6}{precision:>10}"
                f"{'channels-last' if channels_last else 'contiguous':>14}")
        if batch in args.cpu_batches:
            cpu = bare_update_rate(network, batch, "cpu", seconds=args.cpu_seconds, warmup=1,
                                   config=config)
            line += f"{cpu:>11.1f}"
        else:
            line += f"{'-':>11}"
        if cuda:
            gpu = bare_update_rate(network, batch, "cuda", seconds=args.seconds, warmup=20,
                                   config=config)
            line += f"{gpu:>12.1f}{gpu * batch:>16.0f}"
        print(line, flush=True)
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
