"""The one owner of Algorithm 1's pace: how often a table is sampled per env step of experience.

After Reverb's rate limiters. `MinSize`: nothing is sampled before a table holds enough items.
`SampleToInsertRatio`: samples stay near `samples_per_insert` times the env steps inserted,
and both sides are held to it: sampling waits when it would run more than `error_buffer`
samples ahead of experience, and (under `replay.pacing = cadence`) inserting waits when
experience runs more than `insert_slack` env steps ahead of the samples (`inserts_ahead`: the
replay server reports it, and actors hold their data until it clears). So the learner asks for
batches as fast as it computes, and the ratio holds whether the learner or the actors are the
slower side.

An insert is weighed in env steps: a D1 transition is one step, a D2 transition (an option) the
N steps it lasted, so both tables see the same samples per step of experience, as Algorithm 1
updates both networks at every step. The count starts at the first sample request that finds
the table at its minimum size, so readiness brings no burst beyond `error_buffer`, and a table
that nobody samples yet (the meta-controller's while the controller is pre-trained alone) never
holds the actors back nor owes a backlog once its learner starts.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from typing import Any

from hdqn.common.config import Config, updates_per_env_step


class RateLimiter:
    """Counts the inserts (in env steps) and samples of one table.

    With the count started (at `ready_at` inserts), a batch of B may be sampled when
    samples + B <= samples_per_insert * (inserts - ready_at) + error_buffer, and inserts are
    held while inserts - ready_at >= samples / samples_per_insert + insert_slack.
    `samples_per_insert` None keeps only the minimum size; `insert_slack` None never holds
    inserts. Pass the saved counts to carry them over a restart.
    """

    def __init__(self, min_size: int, samples_per_insert: float | None, error_buffer: float,
                 name: str = "table", inserts: int = 0, samples: int = 0,
                 ready_at: int | None = None, insert_slack: int | None = None) -> None:
        if not isinstance(min_size, int) or isinstance(min_size, bool) or min_size < 1:
            raise ValueError(f"min_size: expected an integer >= 1, got {min_size!r}")
        for what, value in (("samples_per_insert", samples_per_insert),
                            ("error_buffer", error_buffer), ("inserts", inserts),
                            ("samples", samples), ("insert_slack", insert_slack)):
            if value is None and what in ("samples_per_insert", "insert_slack"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{what}: expected a number >= 0, got {value!r}")
        if samples_per_insert == 0:
            raise ValueError("samples_per_insert: 0 would never sample; a network that does "
                             "not learn asks for no batches")
        if insert_slack is not None and samples_per_insert is None:
            raise ValueError("insert_slack: holding inserts needs a samples_per_insert")
        self.min_size = min_size
        self.samples_per_insert = samples_per_insert
        self.error_buffer = float(error_buffer)
        self.name = name
        self.insert_slack = insert_slack
        self._inserts = int(inserts)
        self._samples = int(samples)
        self._ready_at = ready_at
        self._lock = threading.Lock()

    @property
    def inserts(self) -> int:
        return self._inserts

    @property
    def samples(self) -> int:
        return self._samples

    @property
    def ready_at(self) -> int | None:
        """The insert count at which the first request found the table ready (None: not yet)."""
        return self._ready_at

    def on_insert(self, env_steps: int) -> None:
        """`env_steps` of experience went in."""
        with self._lock:
            self._inserts += env_steps

    def try_sample(self, size: int, batch_size: int) -> str | None:
        """Take a batch of `batch_size` from a table holding `size` items: None when it may be
        sampled now (and is counted as sampled), else why it must wait."""
        if size < self.min_size:
            return f"{self.name} holds {size} of the {self.min_size} transitions needed"
        with self._lock:
            if self._ready_at is None:
                self._ready_at = self._inserts
            reason = self._why_waiting(batch_size)
            if reason is None:
                self._samples += batch_size
            return reason

    def why_waiting(self, size: int, batch_size: int) -> str | None:
        """What `try_sample` would answer, counting nothing."""
        if size < self.min_size:
            return f"{self.name} holds {size} of the {self.min_size} transitions needed"
        with self._lock:
            return self._why_waiting(batch_size)

    def _why_waiting(self, batch_size: int) -> str | None:
        if self.samples_per_insert is None or self._ready_at is None:
            return None
        since = self._inserts - self._ready_at
        if self._samples + batch_size <= self.samples_per_insert * since + self.error_buffer:
            return None
        return (f"{self.name} sampling ahead of experience: {self._samples} samples for {since} "
                f"env steps since it was ready, and a batch of {batch_size} would pass "
                f"{self.samples_per_insert:g} per step with a buffer of {self.error_buffer:g}")

    def inserts_ahead(self) -> bool:
        """Whether experience runs more than `insert_slack` env steps ahead of the samples."""
        with self._lock:
            if self.insert_slack is None or self._ready_at is None:
                return False
            return (self._inserts - self._ready_at
                    >= self._samples / self.samples_per_insert + self.insert_slack)

    def samples_per_env_step(self) -> float | None:
        """Samples per env step inserted since the count started (None: not started)."""
        with self._lock:
            if self._ready_at is None or self._inserts <= self._ready_at:
                return None
            return self._samples / (self._inserts - self._ready_at)

    def state(self) -> dict[str, int | None]:
        with self._lock:
            return {"inserts": self._inserts, "samples": self._samples,
                    "ready_at": self._ready_at}


def limiter_for(config: Config, table: str, saved: Mapping[str, Any] | None = None
                ) -> RateLimiter:
    """The limiter of `table` ("d1" or "d2") as `replay.pacing` asks, with the counts `saved`
    by a snapshot, if any."""
    replay = config.replay
    saved = saved or {}
    ratio = configured_ratio(config, table)
    limited = replay.pacing != "off" and ratio > 0
    ready_at = saved.get("ready_at")
    return RateLimiter(getattr(replay, f"{table}_min_size"), ratio if limited else None,
                       replay.error_buffer, name=table, inserts=int(saved.get("inserts", 0)),
                       samples=int(saved.get("samples", 0)),
                       ready_at=None if ready_at is None else int(ready_at),
                       insert_slack=replay.insert_slack_env_steps
                       if limited and replay.pacing == "cadence" else None)


def configured_ratio(config: Config, table: str) -> float:
    """Samples per env step that Algorithm 1's cadence asks of `table`."""
    return updates_per_env_step(config.learner, table) * config.learner.batch_size
