"""The rate limiter: no sampling before MinSize, then samples stay within the error buffer."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hdqn.replay_server.storage import RateLimiter


def test_nothing_is_sampled_before_the_minimum_size():
    limiter = RateLimiter(500, 8.0, 1000.0, name="d1")
    assert limiter.check(120, 32) == "d1 holds 120 of the 500 transitions needed"
    limiter.on_insert(500)
    assert limiter.check(500, 32) is None


def test_a_greedy_learner_is_held_within_the_buffer_of_the_ratio():
    spi, buffer, min_size, batch = 8.0, 2000.0, 500, 32
    limiter = RateLimiter(min_size, spi, buffer, name="d1")
    rng = np.random.default_rng(0)
    size = 0
    for _ in range(2000):
        chunk = int(rng.integers(1, 100))
        limiter.on_insert(chunk)
        size += chunk
        while limiter.check(size, batch) is None:  # the learner samples whenever it may
            limiter.on_sample(batch)
        if size >= min_size:
            target = spi * (limiter.inserts - min_size)
            assert target - buffer - batch <= limiter.samples <= target + buffer
    reason = limiter.check(size, batch)
    assert reason is not None and "d1 sampling ahead of inserts" in reason
    ratio = limiter.samples / (limiter.inserts - min_size)
    assert abs(ratio - spi) <= (buffer + batch) / (limiter.inserts - min_size)


def test_ratio_zero_keeps_only_the_minimum_size():
    limiter = RateLimiter(10, 0.0, 0.0)
    limiter.on_insert(10)
    limiter.on_sample(10**9)
    assert limiter.check(10, 32) is None


def test_counts_carry_over_a_restart():
    limiter = RateLimiter(100, 4.0, 64.0, inserts=1000, samples=3600)
    assert limiter.check(1000, 32) is None
    assert limiter.check(1000, 200) is not None
    uncounted = RateLimiter(100, 4.0, 64.0)  # a restored table whose counts were not carried
    assert uncounted.check(1000, 32) == "table counted 0 of the 100 inserts after which " \
        "sampling starts"


def test_counters_are_exact_under_threads():
    limiter = RateLimiter(1, 1.0, 10.0)

    def hammer(method):
        for _ in range(20_000):
            method(1)

    threads = [threading.Thread(target=hammer, args=(m,)) for m in
               (limiter.on_insert, limiter.on_sample) * 2]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    assert limiter.inserts == limiter.samples == 40_000


@pytest.mark.parametrize("args", [(0, 1.0, 1.0), (10, -1.0, 1.0), (10, 1.0, float("nan"))])
def test_bad_settings_are_refused(args):
    with pytest.raises(ValueError):
        RateLimiter(*args)
