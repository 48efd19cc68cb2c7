"""Does Algorithm 1's cadence hold when the learner is slower than the actors? The real rate
limiters (built as the replay server builds them) and the real `Learner` (which networks learn
in which phase), replayed over a paper-length run without networks or processes.

Actors make `--actor-steps-per-s` env steps a second unless a replay server asks them to hold,
which they learn `--poll-s` late (a paced actor asks that often); every step goes into D1 and
every option of `--option-steps` into D2. The learner computes `--learner-updates-per-s`
updates a second, whichever network, and trains on every batch the limiters answer. Printed
per table, for each `replay.pacing`: env steps made, samples per env step (configured and
measured since the table was first asked for a batch), updates, the share of time the actors
were held and the learner idle, and whether the run reached its end (no deadlock).

Run: .venv/bin/python -m bench.cadence [--env-steps 4300000] [--pretrain-controller-only]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import torch

from hdqn.common.config import Config, load_config
from hdqn.common.domains import make_domain
from hdqn.common.transport.messages import ReplayProgress
from hdqn.learner.core import Learner
from hdqn.replay_server.rate_limiter import RateLimiter, configured_ratio, limiter_for


@dataclass
class Replayed:
    """What one replayed run did."""

    pacing: str
    env_steps: int = 0
    seconds: float = 0.0
    held_s: float = 0.0
    idle_s: float = 0.0
    finished: bool = False
    updates: dict[str, int] = field(default_factory=dict)
    configured: dict[str, float] = field(default_factory=dict)
    measured: dict[str, float | None] = field(default_factory=dict)
    meta_started_at: int | None = None  # env steps at the meta-controller's first update


def simulate(config: Config, env_steps: int, actor_steps_per_s: float,
             learner_updates_per_s: float, option_steps: int = 67, poll_s: float = 0.05,
             dt: float = 0.01, max_seconds: float = 1e7) -> Replayed:
    """One run of `env_steps` under `config`'s pacing, in ticks of `dt` simulated seconds."""
    core = Learner(config, make_domain(config), torch.device("cpu"))
    limiters: dict[str, RateLimiter] = {t: limiter_for(config, t) for t in ("d1", "d2")}
    tables = {name: step.table for name, step in core.update_steps.items()}
    capacity = {"d1": config.replay.d1_capacity, "d2": config.replay.d2_capacity}
    batch = config.learner.batch_size
    result = Replayed(config.replay.pacing, updates=dict.fromkeys(tables, 0),
                      configured={t: configured_ratio(config, t) for t in set(tables.values())})
    steps = options = 0
    budget = carry = 0.0
    held = False
    next_poll = 0.0
    now = 0.0
    while steps < env_steps and now < max_seconds:
        if now >= next_poll:  # what the actors saw when they last asked
            held = any(limiter.inserts_ahead() for limiter in limiters.values())
            next_poll = now + poll_s
        if held:
            result.held_s += dt
        else:
            carry += actor_steps_per_s * dt
            made, carry = int(carry), carry - int(carry)
            limiters["d1"].on_insert(made)
            before, steps = steps, steps + made
            ended = steps // option_steps - before // option_steps
            if ended:
                options += ended
                limiters["d2"].on_insert(ended * option_steps)
        core.observe("replay", ReplayProgress(1, steps))
        sizes = {"d1": min(steps, capacity["d1"]), "d2": min(options, capacity["d2"])}
        budget += learner_updates_per_s * dt
        while budget >= 1:
            trained = False
            for name, table in tables.items():
                if budget >= 1 and core.wants(name) and \
                        limiters[table].try_sample(sizes[table], batch) is None:
                    result.updates[name] += 1
                    budget -= 1
                    trained = True
                    if name == "meta" and result.meta_started_at is None:
                        result.meta_started_at = steps
            if not trained:
                result.idle_s += dt * min(1.0, budget / max(learner_updates_per_s * dt, 1e-9))
                budget = 0.0
        now += dt
    result.env_steps, result.seconds, result.finished = steps, now, steps >= env_steps
    result.measured = {t: limiters[t].samples_per_env_step() for t in result.configured}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-steps", type=int, default=4_300_000)
    parser.add_argument("--actor-steps-per-s", type=float, default=15_000.0,
                        help="what the actors make unheld (a 16-core box: 14 actors of 8 envs)")
    parser.add_argument("--learner-updates-per-s", type=float, default=500.0,
                        help="updates a second, any network (here: the slower side)")
    parser.add_argument("--option-steps", type=int, default=67)
    parser.add_argument("--poll-s", type=float, default=0.05)
    parser.add_argument("--pretrain-controller-only", action="store_true",
                        help="phase 1 trains Q1 alone, then both (the phase switch)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE")
    args = parser.parse_args()
    base = [*args.overrides]
    if args.pretrain_controller_only:
        base.append("learner.pretrain_controller_only=true")
    print(f"paper profile{', ' + ', '.join(base) if base else ''}: {args.env_steps:,} env "
          f"steps; actors {args.actor_steps_per_s:,.0f} env steps/s unheld, learner "
          f"{args.learner_updates_per_s:,.0f} updates/s, options of {args.option_steps}")
    print(f"{'pacing':<11} {'table':<5} {'configured':>10} {'measured':>9} {'updates':>11} "
          f"{'env steps':>11} {'sim hours':>9} {'held':>6} {'idle':>6} {'finished':>8}")
    for pacing in ("cadence", "throughput"):
        config = load_config(overrides=[*base, f"replay.pacing={pacing}"])
        seconds = args.env_steps / args.actor_steps_per_s * 40 + 3600
        result = simulate(config, args.env_steps, args.actor_steps_per_s,
                          args.learner_updates_per_s, args.option_steps, args.poll_s,
                          max_seconds=seconds)
        for name, table in (("controller", "d1"), ("meta", "d2")):
            measured = result.measured.get(table)
            print(f"{pacing:<11} {table:<5} {result.configured[table]:>10.2f} "
                  f"{'-' if measured is None else f'{measured:.2f}':>9} "
                  f"{result.updates[name]:>11,} {result.env_steps:>11,} "
                  f"{result.seconds / 3600:>9.2f} {result.held_s / result.seconds:>6.0%} "
                  f"{result.idle_s / result.seconds:>6.0%} {result.finished!s:>8}")
        if result.meta_started_at is not None and args.pretrain_controller_only:
            print(f"{'':<11} the meta-controller's first update at {result.meta_started_at:,} "
                  f"env steps (phase 1 ends at {config.exploration.phase1_steps:,})")


if __name__ == "__main__":
    main()
