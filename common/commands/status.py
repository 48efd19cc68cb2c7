"""`hdqn status`: who is alive in a run, and their counters.

Presence comes from liveliness tokens (hdqn/<run>/alive/<role>/<id>), counters from each
process's status queryable (hdqn/<run>/status/<role>/<id>), each named by the key its reply came
on. Counter names every role reports: actor: env_steps, episodes, param_version, mean_return,
goal_success; learner: updates (and per network), param_version, updates_per_s; replay:
env_steps, d1 and d2 maps with size and inserted.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from hdqn.common.cli import add_config_arguments, config_from_args
from hdqn.common.failures import ProcessMissing
from hdqn.common.transport.keys import Keys
from hdqn.common.transport.session import (
    add_zenoh_arguments,
    alive_members,
    collect_status,
    open_session,
    zenoh_settings,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)
    add_zenoh_arguments(parser, "status")  # read-only
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for replies")


def summarise(status: dict[str, dict]) -> dict[str, Any]:
    """Run-wide figures for a progress line."""
    actors = [s for k, s in status.items() if k.startswith("actor/")]
    learner = next((s for k, s in status.items() if k.startswith("learner/")), {})
    replay = next((s for k, s in status.items() if k.startswith("replay/")), {})
    episodes = sum(int(a.get("episodes", 0)) for a in actors)
    weights = [(int(a.get("episodes", 0)), a) for a in actors if a.get("episodes")]
    total = sum(w for w, _ in weights) or 1
    return {
        "actors": len(actors),
        "env_steps": sum(int(a.get("env_steps", 0)) for a in actors),
        "episodes": episodes,
        "mean_return": sum(w * float(a.get("mean_return", 0.0)) for w, a in weights) / total,
        "goal_success": sum(w * float(a.get("goal_success", 0.0)) for w, a in weights) / total,
        "updates": int(learner.get("updates", 0)),
        "param_version": int(learner.get("param_version", 0)),
        "d1_size": int(replay.get("d1", {}).get("size", 0)),
        "d2_size": int(replay.get("d2", {}).get("size", 0)),
        # Algorithm 1's cadence as kept: D1's samples per inserted env step, and what it asks
        "d1_pace": replay.get("d1", {}).get("samples_per_env_step"),
        "d1_ratio": replay.get("d1", {}).get("configured_samples_per_env_step"),
        "held_s": sum(float(a.get("held_s", 0.0)) for a in actors),
    }


def _format(alive: set[str], status: dict[str, dict]) -> str:
    lines = []
    for name in sorted(alive | set(status)):
        counters = status.get(name)
        state = "alive" if name in alive else "not alive (answered status)"
        if counters is None:
            lines.append(f"{name:<24} {state}, no status reply")
            continue
        shown = ", ".join(f"{k}={v}" for k, v in counters.items() if not isinstance(v, dict))
        lines.append(f"{name:<24} {state}: {shown}")
        lines.extend(f"{'':<26}{k}: {json.dumps(v)}" for k, v in counters.items()
                     if isinstance(v, dict))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    settings = zenoh_settings(args, config)
    keys = Keys(config.run.name)
    with open_session(settings) as session:
        alive = {f"{role}/{ident}" for role, ident in alive_members(
            session, keys, timeout_s=args.timeout)}
        status = collect_status(session, keys, timeout_s=args.timeout)
    if args.json:
        print(json.dumps({"alive": sorted(alive), "status": status}, indent=1))
    elif alive or status:
        print(f"run {config.run.name}:")
        print(_format(alive, status))
    if not alive:
        raise ProcessMissing(f"no process alive in run {config.run.name}: start it with "
                             f"`hdqn train --run {config.run.name}`, or check --run and "
                             f"--connect")
    return 0
