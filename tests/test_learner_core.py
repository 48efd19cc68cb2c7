"""The learner's core without Zenoh: experience counting, the cadence it keeps with the replay
server's limiters (replayed: bench/cadence.py), targets, broadcasts, checkpoints, seeding."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from bench.cadence import simulate
from hdqn.common.config import load_config
from hdqn.common.domains import make_domain
from hdqn.common.model.checkpoint import CheckpointError, check_fits
from hdqn.common.transport.messages import ReplayProgress, Sender
from hdqn.learner.core import EpisodeStats, Learner
from hdqn.learner.process import learner_threads
from tests.conftest import d1_batch, d2_batch

CPU = torch.device("cpu")
LEARNER = Sender("default", "learner", "0")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def learner_core(*overrides: str, clock=None) -> Learner:
    config = load_config(None, ["learner.batch_size=4", *overrides], "test")
    torch.manual_seed(0)
    kwargs = {} if clock is None else {"clock": clock}
    return Learner(config, make_domain(config), CPU, **kwargs)


def batch_for(name: str, rng: np.random.Generator):
    return d2_batch(rng, 4) if name == "meta" else d1_batch(rng, 4)


def test_experience_is_counted_once_per_replay_incarnation():
    core = learner_core()
    core.observe("0", ReplayProgress(incarnation=7, env_steps=500))
    core.observe("0", ReplayProgress(incarnation=7, env_steps=500))  # the same answer again
    core.observe("0", ReplayProgress(incarnation=7, env_steps=800))
    assert core.env_steps == 800
    core.observe("0", ReplayProgress(incarnation=9, env_steps=120))  # restarted: counts anew
    assert core.env_steps == 920
    core.observe("0", ReplayProgress(incarnation=7, env_steps=700))  # a late, older answer
    assert core.env_steps == 920


def replayed(*overrides: str, env_steps: int, actors: float, learner: float):
    """The real limiters and Learner over a simulated run (bench/cadence.py)."""
    config = load_config(None, list(overrides), "test")
    return simulate(config, env_steps, actor_steps_per_s=actors, learner_updates_per_s=learner,
                    option_steps=40, dt=0.05)


@pytest.mark.parametrize(("actors", "learner"), [(4_000.0, 40.0), (100.0, 400.0)])
def test_the_cadence_holds_whichever_side_is_slower(actors, learner):
    """A learner 50 times slower than the actors, then 20 times faster: both tables are
    sampled at 8 per env step, the run ends (no deadlock), and only the slow learner holds
    the actors back."""
    result = replayed(env_steps=30_000, actors=actors, learner=learner)
    assert result.finished
    for table, ratio in result.configured.items():
        assert ratio == 8.0
        assert 0.9 * ratio <= result.measured[table] <= 1.05 * ratio, table
    held = result.held_s / result.seconds
    assert held > 0.9 if learner < actors else held < 0.01


def test_throughput_pacing_lets_a_slow_learner_fall_behind_the_ratio():
    result = replayed("replay.pacing=throughput", env_steps=30_000, actors=4_000.0,
                      learner=40.0)
    assert result.finished and result.held_s == 0
    assert result.measured["d1"] < 0.2 * result.configured["d1"]


def test_the_meta_controller_may_learn_at_a_fraction_of_the_controllers_cadence():
    result = replayed("run.domain=minigrid", "learner.meta_update_ratio=0.5",
                      "learner.batch_size=64", env_steps=40_000, actors=3_000.0, learner=200.0)
    assert result.configured == {"d1": 16.0, "d2": 8.0}
    for table, ratio in result.configured.items():
        assert 0.9 * ratio <= result.measured[table] <= 1.05 * ratio, table
    assert 1.8 <= result.updates["controller"] / result.updates["meta"] <= 2.2


def test_a_controller_pretrained_alone_never_stalls_and_the_meta_starts_without_a_backlog():
    """Phase 1 trains Q1 alone, so nobody samples D2: it must not hold the actors, and once
    phase 2 starts Q2 learns at the cadence from then on, not 8 samples for every phase-1 step."""
    result = replayed("learner.pretrain_controller_only=true", "exploration.phase1_steps=15_000",
                      env_steps=30_000, actors=4_000.0, learner=40.0)
    assert result.finished
    assert result.meta_started_at is not None and 15_000 <= result.meta_started_at <= 15_100
    assert 0.9 * 8 <= result.measured["d1"] <= 1.05 * 8
    assert 0.8 * 8 <= result.measured["d2"] <= 1.05 * 8  # since phase 2, the slack within
    assert result.updates["meta"] * 32 <= 8 * 15_000 + 1_024 + 32


def test_the_same_seed_starts_from_the_same_weights_and_another_does_not():
    def weights(seed: int) -> list[torch.Tensor]:
        config = load_config(None, [f"run.seed={seed}"], "test")
        core = Learner(config, make_domain(config), CPU)
        return [p.detach().clone() for learner in core.update_steps.values()
                for p in learner.online.parameters()]

    first, again, other = weights(5), weights(5), weights(6)
    assert all(torch.equal(a, b) for a, b in zip(first, again, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(first, other, strict=True))


def test_the_controller_may_pretrain_alone_in_phase_1():
    core = learner_core("learner.pretrain_controller_only=true", "exploration.phase1_steps=1000")
    core.observe("0", ReplayProgress(1, 500))
    assert core.wants("controller") and not core.wants("meta")
    core.observe("0", ReplayProgress(1, 1000))
    assert core.wants("meta")
    both = learner_core("exploration.phase1_steps=1000")
    both.observe("0", ReplayProgress(1, 500))
    assert both.wants("meta")  # Algorithm 1 as written


def test_a_hard_target_is_copied_every_so_many_env_steps():
    core = learner_core("learner.target_update=hard", "learner.target_every_env_steps=1000")
    for steps in range(0, 10_001, 250):
        core.observe("0", ReplayProgress(1, steps))
    assert all(learner.target_copies == 10 for learner in core.update_steps.values())
    assert core.counters()["meta_target_copies"] == 10


def test_parameters_go_out_every_k_updates_with_the_schedule():
    core = learner_core("learner.broadcast_every=3", "exploration.phase1_steps=1000",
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
    core = learner_core("run.agent=dqn", "exploration.dqn_anneal_steps=1000")
    assert set(core.update_steps) == {"q"}
    core.observe("0", ReplayProgress(1, 500))
    assert core.epsilon == pytest.approx(0.55) and core.phase == 2
    core.train("q", batch_for("q", np.random.default_rng(2)))
    assert set(name.split(".")[0] for name in core.params(LEARNER).arrays) == {"q"}


def test_a_resumed_learner_goes_on_where_the_checkpoint_left_it():
    core = learner_core()
    rng = np.random.default_rng(3)
    core.observe("0", ReplayProgress(4, 2_000))
    for name in ("controller", "meta"):
        core.train(name, batch_for(name, rng))
    core.params(LEARNER)
    state = core.checkpoint_state()
    resumed = learner_core()
    resumed.resume(state)
    assert (resumed.env_steps, resumed.version) == (2_000, 1)
    resumed.observe("0", ReplayProgress(4, 2_000))  # the same server: nothing new
    assert resumed.env_steps == 2_000
    assert [learner.updates for learner in resumed.update_steps.values()] == [1, 1]
    flat = learner_core("run.agent=dqn")
    with pytest.raises(CheckpointError, match="holds networks"):
        check_fits(state, "saved", goal_names=state["goal_names"],
                   networks={name: step.online for name, step in flat.update_steps.items()})


def test_a_diverging_batch_is_skipped_and_counted():
    core = learner_core("learner.huber_delta=0")
    core.observe("0", ReplayProgress(1, 100))
    bad = dataclasses.replace(batch_for("meta", np.random.default_rng(4)),
                              extrinsic_return=np.full(4, 3e38, np.float32))
    with pytest.raises(FloatingPointError):
        core.train("meta", bad)
    assert core.skipped == 1 and core.update_steps["meta"].updates == 0


def test_checkpoints_are_due_on_their_clock():
    now = [0.0]
    core = learner_core("learner.checkpoint_every_s=30", clock=lambda: now[0])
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
                   "param_version": 1.0, "chosen_0": 2.0, "reached_0": 1.0, "chosen_1": 0.0,
                   "epsilon1_0": 0.1 * (episode + 1)})
    values = stats.summarise(version=3)
    assert values["actors/extrinsic_return"] == 100.0 and values["actors/key"] == pytest.approx(
        2 / 3)
    assert values["actors/param_lag"] == 2.0 and values["actors/episodes"] == 3.0
    assert values["goals/success/key"] == 0.5 and "goals/success/door" not in values
    # the controller's exploration per goal, as the actors report it
    assert values["goals/epsilon1/key"] == pytest.approx(0.2)
    assert "goals/epsilon1/door" not in values
    for _ in range(20_000):
        stats.add({"extrinsic_return": 0.0})
    assert stats.summarise(version=0)["actors/episodes"] == 10_000


def test_a_paced_cpu_learner_takes_every_core_and_an_unpaced_one_takes_one():
    cores = len(os.sched_getaffinity(0))
    assert learner_threads(load_config(), CPU) == cores
    assert learner_threads(load_config(overrides=["replay.pacing=throughput"]), CPU) == 1
    assert learner_threads(load_config(), torch.device("cuda")) == 1
    assert learner_threads(load_config(overrides=["learner.torch_threads=3"]), CPU) == 3
