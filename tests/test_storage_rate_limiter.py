"""The rate limiter: no sampling before MinSize, then samples per env step stay within the
error buffer of the ratio, counted from the moment the table was ready."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hdqn.replay_server.rate_limiter import RateLimiter


def test_nothing_is_sampled_before_the_minimum_size():
    limiter = RateLimiter(500, 8.0, 1000.0, name="d1")
    assert limiter.check(120, 32) == "d1 holds 120 of the 500 transitions needed"
    limiter.on_insert(500, 500)
    assert limiter.check(500, 32) is None


def test_a_greedy_learner_is_held_within_the_buffer_of_the_ratio():
    spi, buffer, min_size, batch = 8.0, 2000.0, 500, 32
    limiter = RateLimiter(min_size, spi, buffer, name="d1")
    rng = np.random.default_rng(0)
    size = 0
    for _ in range(2000):
        chunk = int(rng.integers(1, 100))
        size += chunk
        limiter.on_insert(chunk, size)
        while limiter.check(size, batch) is None:  # the learner samples whenever it may
            limiter.on_sample(batch)
        if size >= min_size:
            target = spi * (limiter.inserts - limiter.ready_at)
            assert target - buffer - batch <= limiter.samples <= target + buffer
    reason = limiter.check(size, batch)
    assert reason is not None and "d1 sampling ahead of experience" in reason
    ratio = limiter.samples / (limiter.inserts - limiter.ready_at)
    assert abs(ratio - spi) <= (buffer + batch) / (limiter.inserts - limiter.ready_at)


def test_options_are_weighed_in_env_steps_so_both_tables_allow_the_same_rate():
    """D1 inserts one item per env step, D2 one per option of N steps: counted in env steps,
    both tables allow the same samples per env step (Algorithm 1 updates both every step)."""
    d1, d2 = RateLimiter(100, 8.0, 64.0, "d1"), RateLimiter(10, 8.0, 64.0, "d2")
    d1_size = d2_size = 0
    d1_samples = d2_samples = 0
    for option in range(2_000):
        steps = 30 + option % 41  # options of 30 to 70 steps, as in random play
        d1_size, d2_size = d1_size + steps, d2_size + 1
        d1.on_insert(steps, d1_size)
        d2.on_insert(steps, d2_size)
        for limiter in (d1, d2):
            while limiter.check(d1_size if limiter is d1 else d2_size, 32) is None:
                limiter.on_sample(32)
        d1_samples, d2_samples = d1.samples, d2.samples
    assert 0.95 <= d2_samples / d1_samples <= 1.05


def test_readiness_brings_no_burst_beyond_the_error_buffer():
    limiter = RateLimiter(1_000, 8.0, 320.0, "d2")
    for size in range(1, 1_000):  # 999 options of 60 steps before the table is ready
        limiter.on_insert(60, size)
    limiter.on_insert(60, 1_000)
    burst = 0
    while limiter.check(1_000, 32) is None:
        limiter.on_sample(32)
        burst += 1
    assert burst == 10  # the buffer's worth, not 8 x 60,000 env steps' worth


def test_inserts_run_ahead_only_past_the_slack_over_what_samples_call_for():
    limiter = RateLimiter(min_size=10, samples_per_insert=2.0, error_buffer=8, insert_slack=100)
    limiter.on_insert(10, size=10)  # ready at 10 steps
    assert not limiter.inserts_ahead()
    limiter.on_insert(99, size=109)
    assert not limiter.inserts_ahead()
    limiter.on_insert(1, size=110)  # 100 steps since ready, none sampled
    assert limiter.inserts_ahead()
    limiter.on_sample(2)  # samples call for one step
    assert not limiter.inserts_ahead()
    assert not RateLimiter(10, 2.0, 8).inserts_ahead()  # no slack: actors are never held


def test_ratio_zero_keeps_only_the_minimum_size():
    limiter = RateLimiter(10, 0.0, 0.0)
    limiter.on_insert(10, 10)
    limiter.on_sample(10**9)
    assert limiter.check(10, 32) is None


def test_counts_carry_over_a_restart():
    limiter = RateLimiter(100, 4.0, 64.0, inserts=1000, samples=3560, ready_at=100)
    assert limiter.check(1000, 32) is None
    assert limiter.check(1000, 200) is not None
    assert limiter.state() == {"inserts": 1000, "samples": 3560, "ready_at": 100}


def test_counters_are_exact_under_threads():
    limiter = RateLimiter(1, 1.0, 10.0)

    def hammer(method):
        for _ in range(20_000):
            method(1)

    threads = [threading.Thread(target=hammer, args=(m,)) for m in
               (lambda n: limiter.on_insert(n, 1), limiter.on_sample) * 2]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    assert limiter.inserts == limiter.samples == 40_000


@pytest.mark.parametrize("args", [(0, 1.0, 1.0), (10, -1.0, 1.0), (10, 1.0, float("nan"))])
def test_bad_settings_are_refused(args):
    with pytest.raises(ValueError):
        RateLimiter(*args)
