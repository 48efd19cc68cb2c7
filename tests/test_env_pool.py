"""Environments in worker processes (`EnvPool`) play the very game of in-process ones.

The loop over real Montezuma's Revenge, with greedy seeded networks as bench_actor plays, emits
the same transitions, frames, options and episode ends when its environments step in a worker
process, two halves pipelined, as when they step in place. A worker that dies or fails raises a
clear error at once instead of hanging the actor; closing the pool ends its workers, and its
workers end when the actor is killed. The process tests use CartPole, which starts in a blink.
"""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from hdqn.actors.env_pool import REPLY_TIMEOUT_S, EnvPool, EnvWorkerError
from hdqn.actors.policy import make_loop, make_networks
from hdqn.common.agents import agent_named
from hdqn.common.algo.exploration import AnnealedGoalEpsilon
from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary, MetaTransition
from hdqn.common.config import Config
from hdqn.common.domains import make_domain
from tests.conftest import wait_until

NETWORK_SEED = 2  # bench_actor's: greedy play that dies about every 35 steps
CARTPOLE = functools.partial(gym.make, "CartPole-v1")


def _gone(pid: int) -> bool:
    """No such process, or only its zombie (an exit not yet reaped by its parent)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


class _Recorder:
    """Everything the loop emits, frames as bytes."""

    def __init__(self) -> None:
        self.records: list[tuple] = []

    def controller_transition(self, t: ControllerTransition) -> None:
        self.records.append(("step", t.env_index, t.episode, t.step, t.goal, t.action,
                             t.intrinsic, t.extrinsic, t.goal_reached, t.terminal,
                             t.truncated, t.state.tobytes(), t.next_state.tobytes()))

    def meta_transition(self, t: MetaTransition) -> None:
        self.records.append(("option", t.env_index, t.episode, t.goal, t.extrinsic_return,
                             t.terminal, t.steps, t.start_state.tobytes(),
                             t.end_state.tobytes(), t.next_goals.tobytes()))

    def episode_end(self, summary: EpisodeSummary) -> None:
        self.records.append(("episode", summary.env_index, summary.episode, summary.steps,
                             summary.extrinsic_return, tuple(summary.goals_chosen),
                             tuple(summary.goals_reached), sorted(summary.events.items())))


def _greedy_play(env_workers: int, steps: int) -> tuple[list[tuple], list[int], int]:
    """(records, worker pids, groups) of greedy play over 4 environments."""
    config = Config()
    domain = make_domain(config)
    torch.manual_seed(NETWORK_SEED)
    recorder = _Recorder()
    loop = make_loop(config, domain, make_networks(agent_named("hdqn"), domain), recorder,
                     lambda _step: 0.0, seed=7, n_envs=4,
                     epsilon1=AnnealedGoalEpsilon(lambda _step: 0.0), env_workers=env_workers)
    try:
        loop.run(max_steps=steps)
    finally:
        loop.close()
    pids = loop.envs.pids if isinstance(loop.envs, EnvPool) else []
    return recorder.records, pids, len(loop.batch.groups)


@pytest.mark.slow  # a worker imports torch, ale-py and OpenCV: seconds on two loaded cores
def test_env_workers_play_the_same_game_as_in_process_envs() -> None:
    torch.set_num_threads(1)
    in_process, _, one_group = _greedy_play(0, 400)
    in_workers, pids, groups = _greedy_play(1, 400)  # both halves queued in one worker
    assert (one_group, groups) == (1, 2)
    assert sum(record[0] == "step" for record in in_process) == 400
    assert sum(record[0] == "episode" for record in in_process) >= 4  # resets in the play
    assert len({record[5] for record in in_process if record[0] == "step"}) > 1  # actions vary
    assert in_workers == in_process
    assert len(pids) == 1 and _gone(pids[0])


def _twin_step(seed: int, action: int) -> np.ndarray:
    """CartPole's observation after a reset with `seed` and one `action`, in this process."""
    twin = gym.make("CartPole-v1")
    twin.reset(seed=seed)
    return twin.step(action)[0]


def test_a_pool_steps_resets_and_gives_every_worker_some_of_each_half() -> None:
    with EnvPool(CARTPOLE, n_envs=5, n_workers=2) as pool:
        assert len(pool) == 5 and pool.groups == ((0, 1, 2), (3, 4))
        observation, _ = pool.reset(4, seed=3)
        expected, _ = gym.make("CartPole-v1").reset(seed=3)
        assert observation.dtype == np.float32 and np.array_equal(observation, expected)
        pool.reset(0, seed=1)
        pool.step_async([4, 0], [1, 0])  # two workers, any order: the results follow it
        (four, *_), (zero, *_) = pool.step_wait()
        assert np.array_equal(four, _twin_step(3, 1)) and np.array_equal(zero, _twin_step(1, 0))
    assert all(_gone(pid) for pid in pool.pids)


def test_an_episode_that_ends_is_reset_in_its_worker_without_a_round_trip() -> None:
    twin = gym.make("CartPole-v1")
    twin.reset(seed=5)
    with EnvPool(CARTPOLE, n_envs=1, n_workers=1) as pool:
        pool.reset(0, seed=5)
        for _ in range(40):  # pushing right topples the pole in about ten steps
            pool.step_async([0], [1])
            (observation, _, terminated, truncated, _), = pool.step_wait()
            expected, _, *over = twin.step(1)
            assert np.array_equal(observation, expected) and [terminated, truncated] == over[:2]
            if terminated or truncated:
                break
        assert terminated
        os.kill(pool.pids[0], signal.SIGKILL)  # that reset was done: it needs no worker
        observation, _ = pool.reset(0, seed=None)
        assert np.array_equal(observation, twin.reset()[0])


def test_a_killed_worker_raises_a_clear_error_at_once() -> None:
    with EnvPool(CARTPOLE, n_envs=4, n_workers=2) as pool:
        for index in range(4):
            pool.reset(index, seed=index)
        os.kill(pool.pids[1], signal.SIGKILL)
        started = time.monotonic()
        with pytest.raises(EnvWorkerError, match=rf"worker 1 \(pid {pool.pids[1]}\) died"):
            pool.step_async([0, 1], [0, 1])
            pool.step_wait()
        took = time.monotonic() - started
        # "died", not "did not answer": the death is seen, without waiting for a reply's timeout
        assert took < REPLY_TIMEOUT_S, f"the dead worker was noticed after {took:.0f} s"
    assert all(_gone(pid) for pid in pool.pids)


def test_a_failing_environment_raises_its_error() -> None:
    with EnvPool(CARTPOLE, n_envs=1, n_workers=1) as pool:
        pool.reset(0, seed=0)
        pool.step_async([0], [7])  # CartPole has two actions
        with pytest.raises(EnvWorkerError, match=r"(?s)failed to step 1 env.*invalid"):
            pool.step_wait()


def test_the_workers_end_when_the_actor_is_killed() -> None:
    script = ("import functools, sys, time, gymnasium as gym\n"
              "from hdqn.actors.env_pool import EnvPool\n"
              "if __name__ == '__main__':\n"
              "    pool = EnvPool(functools.partial(gym.make, 'CartPole-v1'), 4, 2)\n"
              "    print(*pool.pids, flush=True)\n"
              "    time.sleep(60)\n")
    actor = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(pid) for pid in actor.stdout.readline().split()]
        assert len(pids) == 2 and not any(_gone(pid) for pid in pids)
        actor.kill()
        actor.wait(timeout=10)
        wait_until(lambda: all(_gone(pid) for pid in pids), 10.0, "the workers exit")
    finally:
        if actor.poll() is None:
            actor.kill()
            actor.wait(timeout=10)
