"""What a run did, from its metrics: env steps/s, updates/s per network, Algorithm 1's cadence
(per table the samples per inserted env step against the configured ratio, and the share of
time the actors were held), the actors' parameter lag, per-goal success and extrinsic return,
over the run and over its last `--tail` seconds.

Run: .venv/bin/python -m bench.run_summary RUN_DIR [--tail 60] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hdqn.learner.plots import CHOSEN, SUCCESS, Series, metrics_file, read_scalars


def rate(series: Series | None, since: float) -> float:
    """Growth per second of a cumulative series after wall time `since`."""
    if series is None or len(series) < 2:
        return 0.0
    keep = series.wall_time >= since
    if keep.sum() < 2:
        keep = np.ones(len(series), bool)
    times, values = series.wall_time[keep], series.value[keep]
    return float((values[-1] - values[0]) / max(times[-1] - times[0], 1e-9))


def weighted(series: Series | None, since: float) -> float | None:
    if series is None or not len(series):
        return None
    keep = series.wall_time >= since
    return float(series.value[keep].mean()) if keep.any() else float(series.value.mean())


def summarise(run_dir: str | Path, tail_s: float) -> dict:
    scalars = read_scalars(metrics_file(run_dir))
    ends = [s.wall_time.max() for s in scalars.series.values() if len(s)]
    starts = [s.wall_time.min() for s in scalars.series.values() if len(s)]
    if not ends:
        return {"run_dir": str(run_dir), "rows": 0}
    since = max(ends) - tail_s
    summary = {"run_dir": str(run_dir), "seconds": round(max(ends) - min(starts), 1),
               "tail_s": tail_s,
               "env_steps": int(scalars.get("learner/env_steps").value[-1])
               if scalars.get("learner/env_steps") else 0,
               "env_steps_per_s": round(rate(scalars.get("learner/env_steps"), since), 1),
               "updates_per_s": {}, "goals": {}}
    for tag in scalars.series:
        if tag.startswith("learner/") and tag.endswith("_updates"):
            name = tag[len("learner/"):-len("_updates")]
            summary["updates_per_s"][name] = round(rate(scalars.get(tag), since), 1)
    for key, tag in (("param_lag", "actors/param_lag"),
                     ("extrinsic_return", "actors/extrinsic_return")):
        value = weighted(scalars.get(tag), since)
        summary[key] = None if value is None else round(value, 3)
    summary["pace"] = {}
    for table in ("d1", "d2"):
        figures = {key: scalars.get(f"pace/{table}_{key}") for key in (
            "samples_per_env_step", "samples_per_env_step_recent",
            "configured_samples_per_env_step")}
        if all(series is not None and len(series) for series in figures.values()):
            summary["pace"][table] = {key: float(series.value[-1])
                                      for key, series in figures.items()}
    held = weighted(scalars.get("pace/actors_held_share"), since)
    summary["actors_held_share"] = None if held is None else round(held, 3)
    for name in scalars.goal_names():
        chosen, success = scalars.get(CHOSEN + name), scalars.get(SUCCESS + name)
        recent = chosen.wall_time >= since
        ratio = np.nan_to_num(success.at(chosen)) if success is not None else np.zeros(
            len(chosen))
        times = chosen.value[recent].sum()
        summary["goals"][name] = {
            "chosen": int(chosen.value.sum()),
            "success_last": float((ratio * chosen.value)[recent].sum() / times) if times
            else None}
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--tail", type=float, default=60.0)
    parser.add_argument("--json", help="also write the summary here")
    args = parser.parse_args()
    summary = summarise(args.run_dir, args.tail)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    print(f"{summary['run_dir']}: {summary.get('seconds', 0)} s of metrics, "
          f"{summary.get('env_steps', 0):,} env steps")
    print(f"  env steps/s (last {args.tail:.0f} s): {summary.get('env_steps_per_s', 0):,.0f}")
    for name, value in summary.get("updates_per_s", {}).items():
        print(f"  {name} updates/s: {value:,.1f}")
    for table, pace in summary.get("pace", {}).items():
        print(f"  {table} samples per inserted env step: {pace['samples_per_env_step']:.2f} "
              f"(last minute {pace['samples_per_env_step_recent']:.2f}), configured "
              f"{pace['configured_samples_per_env_step']:g}")
    held = summary.get("actors_held_share")
    print(f"  actors held (waiting for the learner), last {args.tail:.0f} s: "
          f"{'-' if held is None else f'{held:.0%}'}")
    print(f"  actors' parameter lag (versions): {summary.get('param_lag')}")
    print(f"  extrinsic return per episode: {summary.get('extrinsic_return')}")
    for name, goal in summary.get("goals", {}).items():
        success = goal["success_last"]
        print(f"  goal {name:<20} chosen {goal['chosen']:>8,}  success (last {args.tail:.0f} s) "
              f"{'-' if success is None else f'{success:.0%}'}")


if __name__ == "__main__":
    main()
