"""The learner's metrics: TensorBoard and CSV under <run_dir>/metrics, one row per scalar."""

from __future__ import annotations

import csv
import threading
import time
from pathlib import Path


class Metrics:
    """Scalars by tag and step, to TensorBoard event files and `scalars.csv`
    (wall_time, step, tag, value), which `hdqn plot` reads, also while the run goes on."""

    def __init__(self, directory: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        directory.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(directory))
        new = not (directory / "scalars.csv").exists()
        self.csv_file = open(directory / "scalars.csv", "a", newline="")  # noqa: SIM115
        self.csv = csv.writer(self.csv_file)
        if new:
            self.csv.writerow(["wall_time", "step", "tag", "value"])
        self.lock = threading.Lock()

    def scalars(self, step: int, values: dict[str, float]) -> None:
        now = time.time()
        with self.lock:
            for tag, value in values.items():
                self.writer.add_scalar(tag, value, step, walltime=now)
                self.csv.writerow([f"{now:.3f}", step, tag, f"{value:.6g}"])

    def flush(self) -> None:
        with self.lock:
            self.writer.flush()
            self.csv_file.flush()

    def close(self) -> None:
        with self.lock:
            self.writer.close()
            self.csv_file.close()


class PaceWatch:
    """Algorithm 1's cadence as the run keeps it, from status replies: per table the samples
    per inserted env step (whole run and recent) against the configured ratio, and the share
    of the last interval the actors spent holding their data (waiting for the learner, or for
    a replay server)."""

    def __init__(self) -> None:
        self._held: dict[str, tuple[float, float]] = {}  # actor -> (held_s, at)

    def scalars(self, status: dict[str, dict], now: float) -> dict[str, float]:
        values: dict[str, float] = {}
        replay = next((s for key, s in sorted(status.items()) if key.startswith("replay/")), {})
        for table in ("d1", "d2"):
            counters = replay.get(table)
            if not isinstance(counters, dict):
                continue
            for key in ("samples_per_env_step", "samples_per_env_step_recent",
                        "configured_samples_per_env_step"):
                value = counters.get(key)
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    values[f"pace/{table}_{key}"] = float(value)
        shares = []
        for key, counters in status.items():
            held = counters.get("held_s")
            if not key.startswith("actor/") or not isinstance(held, (int, float)):
                continue
            before = self._held.get(key)
            self._held[key] = (float(held), now)
            if before is not None and now > before[1]:
                shares.append(min(1.0, max(0.0, (held - before[0]) / (now - before[1]))))
        for key in [k for k in self._held if k not in status]:  # actors that left
            del self._held[key]
        if shares:
            values["pace/actors_held_share"] = float(sum(shares) / len(shares))
        return values
