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
