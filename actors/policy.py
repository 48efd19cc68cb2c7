"""The loop every player runs, and the networks it acts with.

`make_loop` builds the one hierarchical loop around N environments of a domain, with the
critics, goals, exploration and Q-functions the run's agent defines (`common/agents/`); the
actor process, the benchmarks and `hdqn eval` all play through it. The environments live in
the calling process, or in worker processes (`EnvPool`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium.wrappers import TimeLimit
from torch import nn

from hdqn.actors.env_pool import EnvPool
from hdqn.common.agents import Agent, agent_named
from hdqn.common.algo.exploration import GoalEpsilon
from hdqn.common.algo.loop import HierarchicalLoop, TransitionSink
from hdqn.common.config import Config
from hdqn.common.domains import Domain


def make_networks(agent: Agent, domain: Domain,
                  device: torch.device | None = None) -> dict[str, nn.Module]:
    """The networks `agent` acts with, fresh, in eval mode on `device`."""
    return {name: network.to(device or torch.device("cpu")).eval()
            for name, network in agent.make_networks(domain).items()}


def _new_env(domain: Domain, max_episode_steps: int | None) -> Any:
    """One environment of the domain (a module function: an env worker receives it pickled)."""
    env = domain.make_env()
    return env if max_episode_steps is None else TimeLimit(env, max_episode_steps)


def make_loop(config: Config, domain: Domain, networks: dict[str, nn.Module],
              sink: TransitionSink, epsilon: Callable[[int], float], seed: int, n_envs: int,
              epsilon1: GoalEpsilon | None = None, max_episode_steps: int | None = None,
              env_workers: int = 0,
              schedule_step: Callable[[], int] | None = None) -> HierarchicalLoop:
    """The loop of `config.run.agent` over `n_envs` new environments. `epsilon` is the
    learner's schedule: h-DQN's epsilon2, or flat DQN's epsilon over actions; `epsilon1`
    replaces h-DQN's controller exploration (evaluation plays at a fixed epsilon);
    `max_episode_steps` truncates episodes sooner than the domain does; `env_workers` > 0
    steps the environments in that many processes (close the loop to end them);
    `schedule_step` is the step the schedules read (the loop's own count if None)."""
    make_env = functools.partial(_new_env, domain, max_episode_steps)
    envs: Sequence[Any] | EnvPool = (EnvPool(make_env, n_envs, env_workers) if env_workers
                                     else [make_env() for _ in range(n_envs)])
    agent = agent_named(config.run.agent)
    q = agent.q_functions(domain, networks)
    levels = agent.loop_levels(config, domain, n_envs, epsilon, epsilon1)
    try:
        return HierarchicalLoop(envs, q=q, n_actions=domain.shapes.n_actions, sink=sink,
                                rng=np.random.default_rng(seed), seed=seed,
                                schedule_step=schedule_step, **levels)
    except BaseException:  # the first resets failed: end the workers too
        if isinstance(envs, EnvPool):
            envs.close()
        raise
