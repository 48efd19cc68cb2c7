"""The rate limiter: no sampling before MinSize, then samples per env step stay within the
error buffer of the ratio, counted from the first request that found the table ready; under
cadence pacing inserts are held too, so the ratio holds whichever side is slower."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from hdqn.common.config import load_config
from hdqn.replay_server.rate_limiter import RateLimiter, limiter_for


def test_nothing_is_sampled_before_the_minimum_size():
    limiter = RateLimiter(500, 8.0, 1000.0, name="d1")
    assert limiter.try_sample(120, 32) == "d1 holds 120 of the 500 transitions needed"
    assert limiter.samples == 0 and limiter.ready_at is None
    limiter.on_insert(500)
    assert limiter.try_sample(500, 32) is None
    assert (limiter.samples, limiter.ready_at) == (32, 500)


def test_a_greedy_learner_is_held_within_the_buffer_of_the_ratio():
    spi, buffer, min_size, batch = 8.0, 2000.0, 500, 32
    limiter = RateLimiter(min_size, spi, buffer, name="d1")
    rng = np.random.default_rng(0)
    size = 0
    for _ in range(2000):
        chunk = int(rng.integers(1, 100))
        size += chunk
        limiter.on_insert(chunk)
        while limiter.try_sample(size, batch) is None:  # the learner samples whenever it may
            pass
        if size >= min_size:
            target = spi * (limiter.inserts - limiter.ready_at)
            assert target - buffer - batch <= limiter.samples <= target + buffer
    reason = limiter.try_sample(size, batch)
    assert reason is not None and "d1 sampling ahead of experience" in reason
    assert abs(limiter.samples_per_env_step() - spi) <= (
        (buffer + batch) / (limiter.inserts - limiter.ready_at))


def test_a_slow_learner_holds_the_inserts_so_the_ratio_still_holds():
    """The learner takes one batch per 100 env steps the actors could make: held at the slack,
    the actors make only what the learner samples, and the ratio is the configured one."""
    spi, slack, batch = 8.0, 200, 32
    limiter = RateLimiter(100, spi, 64.0, "d1", insert_slack=slack)
    size, held = 0, 0
    for _ in range(20_000):
        if limiter.inserts_ahead():
            held += 1
        else:
            limiter.on_insert(25)
            size += 25
        if _ % 4 == 0:
            limiter.try_sample(size, batch)
    assert held > 10_000  # the actors spent most of the run waiting
    since = limiter.inserts - limiter.ready_at
    assert since <= limiter.samples / spi + slack + 25
    assert 0.9 * spi <= limiter.samples_per_env_step() <= spi


def test_options_are_weighed_in_env_steps_so_both_tables_allow_the_same_rate():
    """D1 inserts one item per env step, D2 one per option of N steps: counted in env steps,
    both tables allow the same samples per env step (Algorithm 1 updates both every step)."""
    d1, d2 = RateLimiter(100, 8.0, 64.0, "d1"), RateLimiter(10, 8.0, 64.0, "d2")
    d1_size = d2_size = 0
    for option in range(2_000):
        steps = 30 + option % 41  # options of 30 to 70 steps, as in random play
        d1_size, d2_size = d1_size + steps, d2_size + 1
        d1.on_insert(steps)
        d2.on_insert(steps)
        for limiter, size in ((d1, d1_size), (d2, d2_size)):
            while limiter.try_sample(size, 32) is None:
                pass
    assert 0.95 <= d2.samples / d1.samples <= 1.05


def test_the_count_starts_at_the_first_request_so_readiness_or_a_late_learner_brings_no_burst():
    limiter = RateLimiter(1_000, 8.0, 320.0, "d2", insert_slack=500)
    for _ in range(2_000):  # 2,000 options of 60 steps that no learner asks for yet
        limiter.on_insert(60)
    assert not limiter.inserts_ahead()  # nobody samples this table: the actors are not held
    burst = 0
    while limiter.try_sample(2_000, 32) is None:
        burst += 1
    assert burst == 10  # the buffer's worth, not 8 x 120,000 env steps' worth
    limiter.on_insert(539)  # the buffer's samples call for 40 steps, then the slack of 500
    assert not limiter.inserts_ahead()
    limiter.on_insert(1)
    assert limiter.inserts_ahead()  # asked for now, so held past the slack


def test_inserts_run_ahead_only_past_the_slack_over_what_samples_call_for():
    limiter = RateLimiter(min_size=10, samples_per_insert=2.0, error_buffer=8, insert_slack=100)
    limiter.on_insert(10)
    assert limiter.try_sample(10, 2) is None  # ready at 10 steps, one step's samples taken
    limiter.on_insert(100)
    assert not limiter.inserts_ahead()  # 100 steps since ready, samples call for 1
    limiter.on_insert(1)
    assert limiter.inserts_ahead()
    assert limiter.try_sample(111, 2) is None  # a held table can always be sampled
    assert not limiter.inserts_ahead()
    free = RateLimiter(10, 2.0, 8)  # throughput pacing: actors are never held
    free.on_insert(10**6)
    free.try_sample(10, 2)
    free.on_insert(10**6)
    assert not free.inserts_ahead()


def test_no_ratio_keeps_only_the_minimum_size():
    limiter = RateLimiter(10, None, 0.0)
    limiter.on_insert(10)
    for _ in range(1000):
        assert limiter.try_sample(10, 32) is None


def test_counts_carry_over_a_restart():
    limiter = RateLimiter(100, 4.0, 64.0, inserts=1000, samples=3560, ready_at=100)
    assert limiter.why_waiting(1000, 32) is None
    assert limiter.why_waiting(1000, 200) is not None
    assert limiter.samples == 3560  # asking why counts nothing
    assert limiter.state() == {"inserts": 1000, "samples": 3560, "ready_at": 100}


def test_counters_are_exact_under_threads():
    limiter = RateLimiter(1, None, 10.0)

    def hammer(method):
        for _ in range(20_000):
            method()

    threads = [threading.Thread(target=hammer, args=(m,)) for m in
               (lambda: limiter.on_insert(1), lambda: limiter.try_sample(1, 1)) * 2]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    assert limiter.inserts == limiter.samples == 40_000


@pytest.mark.parametrize("args", [(0, 1.0, 1.0), (10, -1.0, 1.0), (10, 1.0, float("nan")),
                                  (10, 0.0, 1.0)])
def test_bad_settings_are_refused(args):
    with pytest.raises(ValueError):
        RateLimiter(*args)


@pytest.mark.parametrize(("pacing", "ratio", "slack"), [("cadence", 8.0, 2_000),
                                                        ("throughput", 8.0, None),
                                                        ("off", None, None)])
def test_each_pacing_builds_the_limiters_it_names(pacing, ratio, slack):
    config = load_config(overrides=[f"replay.pacing={pacing}"])
    for table in ("d1", "d2"):
        limiter = limiter_for(config, table)
        assert (limiter.samples_per_insert, limiter.insert_slack) == (ratio, slack)


def test_cadence_is_the_default_in_every_profile_and_domain():
    for profile in ("paper", "test"):
        for domain in ("montezuma", "minigrid"):
            config = load_config(profile=profile, overrides=[f"run.domain={domain}"])
            assert config.replay.pacing == "cadence"
            assert limiter_for(config, "d1").insert_slack is not None
