"""Paced against unpaced, side by side on this machine: the same `hdqn train --profile test`
Montezuma run under `replay.pacing = cadence` (the default: actors wait for the learner, whose
torch threads then take every core) and `replay.pacing = throughput` (actors never wait, the
learner has one thread), one after the other. Printed per run: env steps and updates per
second, the learner's torch threads, per table the samples per inserted env step measured by
the replay server against the configured ratio, and the share of time the actor was held.

Run: .venv/bin/python -m bench.pacing [--seconds 150] [--domain montezuma]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.run_summary import summarise
from hdqn.learner.plots import metrics_file, read_scalars


def last(scalars, tag: str) -> float | None:
    series = scalars.get(tag)
    return float(series.value[-1]) if series is not None and len(series) else None


def one_run(pacing: str, seconds: float, domain: str, root: Path) -> dict:
    run_dir = root / pacing
    command = [sys.executable, "-m", "hdqn.common.cli", "train", "--profile", "test",
               "--domain", domain, "--run", f"pacing-{pacing}", "--run-dir", str(run_dir),
               "--duration", str(seconds), "--set", f"replay.pacing={pacing}",
               "--set", "learner.torch_threads=0"]  # the default outside the test profile
    with open(root / f"{pacing}.log", "w") as log:
        code = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT,
                              timeout=seconds + 300).returncode
    if code:
        sys.exit(f"hdqn train ({pacing}) exited with {code}; see {root / f'{pacing}.log'}")
    summary = summarise(run_dir, tail_s=seconds)
    scalars = read_scalars(metrics_file(run_dir))
    config = json.loads((run_dir / "config.json").read_text())
    threads = next((line.split(" with ")[1].split()[0]
                    for line in (run_dir / "logs" / "learner-0.log").read_text().splitlines()
                    if " torch threads, pacing " in line), None)
    result = {"pacing": pacing, "env_steps": summary["env_steps"],
              "env_steps_per_s": summary["env_steps_per_s"],
              "updates_per_s": summary["updates_per_s"], "learner_threads": threads,
              "held_share": last(scalars, "pace/actors_held_share"),
              "slack_env_steps": config["replay"]["insert_slack_env_steps"]}
    for table in ("d1", "d2"):
        result[table] = {key: last(scalars, f"pace/{table}_{key}") for key in (
            "samples_per_env_step", "samples_per_env_step_recent",
            "configured_samples_per_env_step")}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=150.0)
    parser.add_argument("--domain", default="montezuma", choices=("montezuma", "minigrid"))
    parser.add_argument("--json", help="write the results here too")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="hdqn-pacing-") as root:
        results = [one_run(pacing, args.seconds, args.domain, Path(root))
                   for pacing in ("cadence", "throughput")]
    print(f"{args.domain}, --profile test, {args.seconds:g} s each, one actor, this host")
    print(f"{'pacing':<11} {'env steps':>9} {'steps/s':>8} {'updates/s':>22} {'threads':>7} "
          f"{'D1 samples/step':>16} {'D2 samples/step':>16} {'held':>5}")
    for r in results:
        updates = ", ".join(f"{name} {rate:g}" for name, rate in r["updates_per_s"].items())
        tables = [f"{(r[t]['samples_per_env_step'] or 0):.2f} of "
                  f"{(r[t]['configured_samples_per_env_step'] or 0):g}" for t in ("d1", "d2")]
        held = r["held_share"]
        print(f"{r['pacing']:<11} {r['env_steps']:>9,} {r['env_steps_per_s']:>8.1f} "
              f"{updates:>22} {r['learner_threads'] or '?':>7} {tables[0]:>16} "
              f"{tables[1]:>16} {'-' if held is None else f'{held:.0%}':>5}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
