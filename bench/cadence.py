"""How many updates each network gets over a paper-length run: the real rate limiter and the
learner's cadence, replayed without networks.

4.3M env steps (phase 1 2.3M, then 2M of annealing) arrive; every step goes into D1 and every
option (of a fixed length, as random play has about 30-70 steps) into D2. A learner that is never
the bottleneck (a GPU) samples a batch whenever both the replay server's `RateLimiter` and the
learner's own cadence (`owed_update`) allow it. Printed per network: updates, updates per env
step, the burst allowed the moment its table became ready, and how often its target network is
refreshed, under two rule sets:

- before (this project until the redesign): samples_per_insert 8 per inserted item, so one per
  option in D2; error buffer 100,000; the learner's cadence counted from env step 0; a hard
  target copy every 10,000 updates of each network;
- now: both tables counted in env steps (8 samples per env step, one batch of 32 per 4 steps),
  error buffer 1,024 from the moment a table is ready, the cadence counted from a network's first
  batch; targets soft with tau 0.001 (one time constant is 1,000 updates) or hard every 40,000
  env steps.

Run: .venv/bin/python -m bench.cadence [--option-steps 67 30] [--env-steps 4300000]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from hdqn.common.config import load_config
from hdqn.learner.trainer import origin_at, owed_update
from hdqn.replay_server.rate_limiter import RateLimiter

CHUNK = 10  # env steps between the learner's looks


@dataclass
class Network:
    name: str
    limiter: RateLimiter
    updates: int = 0
    origin: int | None = None
    burst: int = 0  # updates in the first look after the table became ready


def replay(env_steps: int, option_steps: int, rules: str) -> dict[str, Network]:
    config = load_config()
    replay, learner = config.replay, config.learner
    batch, per_step = learner.batch_size, learner.updates_per_env_step
    before = rules == "before"
    limiters = {
        name: RateLimiter(getattr(replay, f"{name}_min_size"), 8.0 if before else per_step * batch,
                          100_000.0 if before else replay.error_buffer, name,
                          ready_at=getattr(replay, f"{name}_min_size") if before else None)
        for name in ("d1", "d2")}
    networks = {"controller": Network("controller", limiters["d1"]),
                "meta": Network("meta", limiters["d2"])}
    sizes = {"d1": 0, "d2": 0}
    capacity = {"d1": replay.d1_capacity, "d2": replay.d2_capacity}
    first_look: dict[str, bool] = {}
    for step in range(CHUNK, env_steps + 1, CHUNK):
        sizes["d1"] = min(capacity["d1"], sizes["d1"] + CHUNK)
        limiters["d1"].on_insert(CHUNK, sizes["d1"])
        if step % option_steps < CHUNK:
            sizes["d2"] = min(capacity["d2"], sizes["d2"] + 1)
            limiters["d2"].on_insert(1 if before else option_steps, sizes["d2"])
        for network, table in zip(networks.values(), ("d1", "d2"), strict=True):
            limiter = network.limiter
            if limiter.check(sizes[table], batch) is not None:
                continue
            start = network.updates
            while limiter.check(sizes[table], batch) is None and owed_update(
                    network.updates, step, 0 if before else network.origin, per_step):
                if network.origin is None:
                    network.origin = origin_at(step, per_step)
                limiter.on_sample(batch)
                network.updates += 1
            if not first_look.get(network.name):
                first_look[network.name] = True
                network.burst = network.updates - start
    return networks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--option-steps", type=int, nargs="+", default=[67, 30])
    parser.add_argument("--env-steps", type=int, default=4_300_000)
    args = parser.parse_args()
    config = load_config()
    tau = config.learner.target_tau
    every = config.learner.target_every_env_steps
    print(f"paper profile, {args.env_steps:,} env steps, batch {config.learner.batch_size}, "
          f"{config.learner.updates_per_env_step:g} updates per env step per network")
    print(f"{'rules':<7} {'option':>6} {'network':<10} {'updates':>10} {'per env step':>12} "
          f"{'burst at ready':>14} {'target refreshes':>28}")
    for option_steps in args.option_steps:
        for rules in ("before", "now"):
            for network in replay(args.env_steps, option_steps, rules).values():
                if rules == "before":
                    targets = f"{network.updates // 10_000} hard copies"
                else:
                    targets = (f"{network.updates * tau:,.0f} soft (tau {tau:g}), or "
                               f"{args.env_steps // every} hard")
                print(f"{rules:<7} {option_steps:>6} {network.name:<10} {network.updates:>10,} "
                      f"{network.updates / args.env_steps:>12.4f} {network.burst:>14,} "
                      f"{targets:>28}")


if __name__ == "__main__":
    main()
