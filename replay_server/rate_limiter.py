"""Keeps learning from starting too early or outrunning acting, after Reverb's rate limiters.

Reverb's `MinSize` lets nothing be sampled before a table holds enough items; its
`SampleToInsertRatio` keeps samples near `samples_per_insert` times the inserts made after that
minimum, give or take `error_buffer` sampled items. Here an insert is weighed in environment
steps: a D1 transition is one step, a D2 transition (an option) is the N steps it lasted, so
both tables allow the same samples per step of experience, as Algorithm 1 updates both networks
at every step. The count starts when the table first reaches its minimum, so readiness brings
no burst beyond `error_buffer`. Sampling that must wait is told why. When `insert_slack` is set,
the limiter also says when experience runs more than that many env steps ahead of what the
samples so far call for (`inserts_ahead`): the replay server reports it and actors then hold
their data (Reverb blocks its writers likewise), which keeps actors at the learner's pace on a
machine too small for both. By default actors are never held back.
"""

from __future__ import annotations

import threading


class RateLimiter:
    """Counts the inserts (in env steps) and samples of one table; says whether a batch may be
    sampled now.

    A batch of B may be sampled when the table holds at least `min_size` items and
    samples + B <= samples_per_insert * (inserts - inserts_when_ready) + error_buffer, where
    samples count from the moment the table was ready. `samples_per_insert` 0 keeps only the
    minimum size. Pass the saved counts to carry them over a restart.
    """

    def __init__(self, min_size: int, samples_per_insert: float, error_buffer: float,
                 name: str = "table", inserts: int = 0, samples: int = 0,
                 ready_at: int | None = None, insert_slack: int = 0) -> None:
        if not isinstance(min_size, int) or isinstance(min_size, bool) or min_size < 1:
            raise ValueError(f"min_size: expected an integer >= 1, got {min_size!r}")
        for what, value in (("samples_per_insert", samples_per_insert),
                            ("error_buffer", error_buffer), ("inserts", inserts),
                            ("samples", samples)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{what}: expected a number >= 0, got {value!r}")
        self.min_size = min_size
        self.samples_per_insert = float(samples_per_insert)
        self.error_buffer = float(error_buffer)
        self.name = name
        self._inserts = int(inserts)
        self._samples = int(samples)
        self._ready_at = ready_at
        self.insert_slack = insert_slack
        self._lock = threading.Lock()

    @property
    def inserts(self) -> int:
        return self._inserts

    @property
    def samples(self) -> int:
        return self._samples

    @property
    def ready_at(self) -> int | None:
        """The insert count at which the table first held `min_size` items (None: not yet)."""
        return self._ready_at

    def on_insert(self, env_steps: int, size: int) -> None:
        """`env_steps` of experience went in; the table now holds `size` items."""
        with self._lock:
            self._inserts += env_steps
            if self._ready_at is None and size >= self.min_size:
                self._ready_at = self._inserts

    def on_sample(self, count: int) -> None:
        with self._lock:
            self._samples += count

    def inserts_ahead(self) -> bool:
        """Whether experience runs more than `insert_slack` env steps ahead of the samples."""
        with self._lock:
            if not self.insert_slack or self.samples_per_insert == 0 or self._ready_at is None:
                return False
            return self._inserts - self._ready_at >= (self._samples / self.samples_per_insert
                                                      + self.insert_slack)

    def check(self, size: int, batch_size: int) -> str | None:
        """None when a batch of `batch_size` may be sampled now, else why it must wait."""
        if size < self.min_size:
            return f"{self.name} holds {size} of the {self.min_size} transitions needed"
        if self.samples_per_insert == 0:
            return None
        with self._lock:
            inserts, samples = self._inserts, self._samples
            since = inserts - (inserts if self._ready_at is None else self._ready_at)
        allowed = self.samples_per_insert * since + self.error_buffer
        if samples + batch_size <= allowed:
            return None
        return (f"{self.name} sampling ahead of experience: {samples} samples for {since} env "
                f"steps since it was ready, and a batch of {batch_size} would pass "
                f"{self.samples_per_insert:g} per step with a buffer of {self.error_buffer:g}")

    def state(self) -> dict[str, int | None]:
        with self._lock:
            return {"inserts": self._inserts, "samples": self._samples,
                    "ready_at": self._ready_at}
