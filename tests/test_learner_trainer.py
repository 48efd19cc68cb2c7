"""The learner's core without Zenoh: experience counting, update cadence, targets, broadcasts,
checkpoints."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.transport.messages import ReplayProgress, Sender
from hdqn.learner.trainer import EpisodeStats, Trainer
from hdqn.replay_server.rate_limiter import RateLimiter
from tests.conftest import d1_batch, d2_batch

CPU = torch.device("cpu")
LEARNER = Sender("default", "learner", "0")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def trainer(*overrides: str, clock=None) -> Trainer:
    config = load_config(None, ["learner.batch_size=4", *overrides], "test")
    torch.manual_seed(0)
    kwargs = {} if clock is None else {"clock": clock}
    return Trainer(config, make_domain(config), CPU, **kwargs)


def batch_for(name: str, rng: np.random.Generator):
    return d2_batch(rng, 4) if name == "meta" else d1_batch(rng, 4)


def test_experience_is_counted_once_per_replay_incarnation():
    core = trainer()
    core.observe("0", ReplayProgress(incarnation=7, env_steps=500))
    core.observe("0", ReplayProgress(incarnation=7, env_steps=500))  # the same answer again
    core.observe("0", ReplayProgress(incarnation=7, env_steps=800))
    assert core.env_steps == 800
    core.observe("0", ReplayProgress(incarnation=9, env_steps=120))  # restarted: counts anew
    assert core.env_steps == 920
    core.observe("0", ReplayProgress(incarnation=7, env_steps=700))  # a late, older answer
    assert core.env_steps == 920


def test_both_networks_make_updates_per_env_step_from_their_first_batch_without_a_burst():
    core = trainer("learner.updates_per_env_step=0.05")
    rng = np.random.default_rng(0)
    core.observe("0", ReplayProgress(1, 50_000))  # much experience before learning starts
    steps = 50_000
    for tick in range(25):
        steps += 40
        core.observe("0", ReplayProgress(1, steps))
        for name in ("controller", "meta"):
            while core.wants(name):
                core.train(name, batch_for(name, rng))
        if tick == 0:
            assert core.learners["controller"].updates <= 3  # not 2,500 at once
    updates = {name: learner.updates for name, learner in core.learners.items()}
    assert updates["controller"] == updates["meta"]
    assert 0.05 * 24 * 40 <= updates["controller"] <= 0.05 * 25 * 40  # from the first batch


def test_the_meta_controller_may_update_at_a_fraction_of_the_controllers_cadence():
    core = trainer("run.domain=minigrid", "replay.insert_slack_env_steps=0",
                   "learner.updates_per_env_step=0.05",
                   "learner.meta_update_ratio=0.5")
    rng, steps = np.random.default_rng(0), 0
    for _ in range(20):
        steps += 100
        core.observe("0", ReplayProgress(1, steps))
        for name in ("controller", "meta"):
            while core.wants(name):
                batch = (d2_batch if name == "meta" else d1_batch)(rng, 4, core.domain.shapes)
                core.train(name, batch)
    updates = {name: learner.updates for name, learner in core.learners.items()}
    assert abs(updates["meta"] - updates["controller"] / 2) <= 2


def test_paced_actors_and_a_learner_that_starts_late_both_keep_moving():
    """Actors held to the learner's pace, a learner that only starts once experience ran far
    ahead: the limiters alone set the cadence, so neither side waits for the other forever."""
    core = trainer("run.domain=minigrid", "replay.insert_slack_env_steps=200",
                   "learner.updates_per_env_step=0.25")
    shapes = core.domain.shapes
    limiters = {name: RateLimiter(min_size=100, samples_per_insert=0.25 * 4, error_buffer=8,
                                  insert_slack=200 if name == "controller" else 0)
                for name in ("controller", "meta")}
    rng, steps = np.random.default_rng(0), 0

    def act(env_steps: int) -> int:
        for limiter in limiters.values():
            limiter.on_insert(env_steps, size=steps + env_steps)
        return steps + env_steps

    while steps < 700:  # the learner is late: experience is 600 steps past ready
        steps = act(50)
    for _ in range(300):
        if not limiters["controller"].inserts_ahead():
            steps = act(10)
        core.observe("0", ReplayProgress(1, steps))
        for name, limiter in limiters.items():
            for _ in range(4):  # a learner faster than the actor
                if core.wants(name) and limiter.check(steps, 4) is None:
                    limiter.on_sample(4)
                    batch = (d2_batch if name == "meta" else d1_batch)(rng, 4, shapes)
                    core.train(name, batch)
    assert steps >= 700 + 2_500  # the actors were let go on again and again
    for learner in core.learners.values():  # at Algorithm 1's cadence, within the buffer
        assert abs(learner.updates - 0.25 * (steps - 100)) <= 8 / 4 + 0.25 * 200


def test_the_controller_may_pretrain_alone_in_phase_1():
    core = trainer("learner.pretrain_controller_only=true", "exploration.phase1_steps=1000")
    core.observe("0", ReplayProgress(1, 500))
    assert core.wants("controller") and not core.wants("meta")
    core.observe("0", ReplayProgress(1, 1000))
    assert core.wants("meta")
    assert trainer("exploration.phase1_steps=1000").wants("meta") is False  # no experience
    both = trainer("exploration.phase1_steps=1000")
    both.observe("0", ReplayProgress(1, 500))
    assert both.wants("meta")  # Algorithm 1 as written


def test_a_hard_target_is_copied_every_so_many_env_steps():
    core = trainer("learner.target_update=hard", "learner.target_every_env_steps=1000")
    for steps in range(0, 10_001, 250):
        core.observe("0", ReplayProgress(1, steps))
    assert all(learner.target_copies == 10 for learner in core.learners.values())
    assert core.counters()["meta_target_copies"] == 10


def test_parameters_go_out_every_k_updates_with_the_schedule():
    core = trainer("learner.broadcast_every=3", "exploration.phase1_steps=1000",
                   "exploration.anneal_steps=1000")
    rng = np.random.default_rng(1)
    core.observe("0", ReplayProgress(1, 500))
    first = core.params(LEARNER)
    assert (first.version, first.epsilon, first.phase) == (1, 1.0, 1)
    assert set(name.split(".")[0] for name in first.arrays) == {"controller", "meta"}
    for _ in range(3):
        assert not core.broadcast_due()
        core.train("controller", batch_for("controller", rng))
    assert core.broadcast_due()
    core.observe("0", ReplayProgress(1, 1500))
    second = core.params(LEARNER)
    assert (second.version, second.phase, second.updates) == (2, 2, 3)
    assert second.epsilon == pytest.approx(0.55)
    assert not core.broadcast_due()


def test_flat_dqn_has_one_network_and_anneals_its_epsilon_from_the_start():
    core = trainer("run.agent=dqn", "exploration.dqn_anneal_steps=1000")
    assert set(core.learners) == {"q"}
    core.observe("0", ReplayProgress(1, 500))
    assert core.epsilon == pytest.approx(0.55) and core.phase == 2
    core.train("q", batch_for("q", np.random.default_rng(2)))
    assert set(name.split(".")[0] for name in core.params(LEARNER).arrays) == {"q"}


def test_a_resumed_trainer_goes_on_where_the_checkpoint_left_it():
    core = trainer()
    rng = np.random.default_rng(3)
    core.observe("0", ReplayProgress(4, 2_000))
    for name in ("controller", "meta"):
        core.train(name, batch_for(name, rng))
    core.params(LEARNER)
    state = core.checkpoint_state()
    resumed = trainer()
    resumed.resume(state)
    assert (resumed.env_steps, resumed.version, resumed.origins) == (2_000, 1, core.origins)
    resumed.observe("0", ReplayProgress(4, 2_000))  # the same server: nothing new
    assert resumed.env_steps == 2_000
    assert [learner.updates for learner in resumed.learners.values()] == [1, 1]
    with pytest.raises(ValueError, match="networks"):
        trainer("run.agent=dqn").resume(state)


def test_a_diverging_batch_is_skipped_and_counted():
    core = trainer("learner.huber_delta=0")
    core.observe("0", ReplayProgress(1, 100))
    bad = dataclasses.replace(batch_for("meta", np.random.default_rng(4)),
                              extrinsic_return=np.full(4, 3e38, np.float32))
    with pytest.raises(FloatingPointError):
        core.train("meta", bad)
    assert core.skipped == 1 and core.learners["meta"].updates == 0


def test_checkpoints_are_due_on_their_clock():
    now = [0.0]
    core = trainer("learner.checkpoint_every_s=30", clock=lambda: now[0])
    assert not core.checkpoint_due()
    now[0] = 31.0
    assert core.checkpoint_due()
    core.checkpoint_state()
    assert not core.checkpoint_due()


def test_episode_statistics_are_summarised_per_goal_and_bounded():
    stats = EpisodeStats(("key", "door"), ("key",))
    assert stats.summarise(version=3) == {}
    for episode in range(3):
        stats.add({"extrinsic_return": 100.0 * episode, "key": float(episode > 0),
                   "param_version": 1.0, "chosen_0": 2.0, "reached_0": 1.0, "chosen_1": 0.0})
    values = stats.summarise(version=3)
    assert values["actors/extrinsic_return"] == 100.0 and values["actors/key"] == pytest.approx(
        2 / 3)
    assert values["actors/param_lag"] == 2.0 and values["actors/episodes"] == 3.0
    assert values["goals/success/key"] == 0.5 and "goals/success/door" not in values
    for _ in range(20_000):
        stats.add({"extrinsic_return": 0.0})
    assert stats.summarise(version=0)["actors/episodes"] == 10_000
