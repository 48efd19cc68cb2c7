"""Keeps learning from starting too early or outrunning acting, after Reverb's rate limiters.

Reverb's `MinSize` lets nothing be sampled before a table holds enough items; its
`SampleToInsertRatio` keeps samples near `samples_per_insert` times the inserts made after that
minimum, give or take `error_buffer` sampled items. Reverb also blocks inserts that run too far
ahead; here actors are never held back (an actor must keep stepping its emulator), so only
sampling waits, and a waiting request is told why.
"""

from __future__ import annotations

import threading


class RateLimiter:
    """Counts inserts and samples of one table and says whether a batch may be sampled now.

    A batch of B may be sampled when the table holds at least `min_size` items and
    samples + B <= samples_per_insert * (inserts - min_size) + error_buffer.
    `samples_per_insert` 0 keeps only the minimum size. The counters are thread-safe; pass
    `inserts` and `samples` to carry the counts of a restored table over.
    """

    def __init__(self, min_size: int, samples_per_insert: float, error_buffer: float,
                 name: str = "table", inserts: int = 0, samples: int = 0) -> None:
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
        self._lock = threading.Lock()

    @property
    def inserts(self) -> int:
        return self._inserts

    @property
    def samples(self) -> int:
        return self._samples

    def on_insert(self, count: int) -> None:
        with self._lock:
            self._inserts += count

    def on_sample(self, count: int) -> None:
        with self._lock:
            self._samples += count

    def check(self, size: int, batch_size: int) -> str | None:
        """None when a batch of `batch_size` may be sampled now, else why it must wait."""
        if size < self.min_size:
            return f"{self.name} holds {size} of the {self.min_size} transitions needed"
        if self.samples_per_insert == 0:
            return None
        with self._lock:
            inserts, samples = self._inserts, self._samples
        if inserts < self.min_size:
            return (f"{self.name} counted {inserts} of the {self.min_size} inserts after which "
                    "sampling starts")
        allowed = self.samples_per_insert * (inserts - self.min_size) + self.error_buffer
        if samples + batch_size <= allowed:
            return None
        ratio = samples / max(1, inserts - self.min_size)
        return (f"{self.name} sampling ahead of inserts: {samples} samples for "
                f"{inserts - self.min_size} inserts past the minimum of {self.min_size} "
                f"(ratio {ratio:.1f}), and a batch of {batch_size} would pass "
                f"{self.samples_per_insert:g} per insert with buffer {self.error_buffer:g}")
