"""The learner's core (`Learner`, as Acme names it), without Zenoh: which networks update, on
what, and what goes out. Each network's update step is an `UpdateStep` (`dqn.py`).

- **Experience** is counted in env steps from the `ReplayProgress` every sample answer carries
  (per replay server and incarnation, so a restarted server is not counted twice).
- **Cadence** is the replay server's rate limiter's alone: it answers a batch only when Algorithm
  1's ratio allows one, and holds the actors when the learner is behind. The core says which
  networks learn now (`wants`) and trains on whatever batch comes, as fast as it computes.
- **Targets**: soft after every update (in the update step), or a hard copy every
  `target_every_env_steps` env steps, here.
- **Parameters** go out every `broadcast_every` updates, with a version and the exploration
  schedule (h-DQN's epsilon2, flat DQN's epsilon); checkpoints every `checkpoint_every_s`.

The process shell (`process.py`) fetches batches, publishes what this decides, and answers
status with `counters()`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from hdqn.common.agents import agent_named
from hdqn.common.config import Config, to_dict, updates_per_env_step
from hdqn.common.domains import Domain
from hdqn.common.model.params import pack_networks
from hdqn.common.transport.messages import Batch, Params, ReplayProgress, Sender
from hdqn.learner.dqn import UpdateStep, make_learners

MAX_EPISODE_STATS = 10_000  # actor episodes waiting to be summarised, at most
_SEEN = "replay_seen."  # checkpoint counters: env steps of each replay incarnation counted


@dataclass
class Figures:
    """What one update reports, for the metrics."""

    name: str
    loss: float
    mean_q: float
    mean_target: float
    grad_norm: float
    updates: int
    td_errors: np.ndarray


class Learner:
    """The run's networks, their update steps, the schedule, versions and checkpoints."""

    def __init__(self, config: Config, domain: Domain, device: torch.device,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config, self.domain, self.clock = config, domain, clock
        self.agent = agent_named(config.run.agent)
        torch.manual_seed(config.run.seed)  # the same run.seed starts from the same weights
        self.update_steps: dict[str, UpdateStep] = make_learners(self.agent, config.learner,
                                                                 domain, device)
        self.schedule = self.agent.schedule(config)
        self.phase1_steps = self.agent.phase1_steps(config)
        self.env_steps = 0
        self.version = 0
        self._seen: dict[str, int] = {}  # "<server>.<incarnation>" -> env steps counted
        lc = config.learner
        self._next_copy = {name: lc.target_every_env_steps for name in self.update_steps}
        self._since_broadcast = 0
        self._last_checkpoint = clock()
        self.skipped = 0

    # --- experience and cadence --------------------------------------------------------
    def observe(self, server: str, progress: ReplayProgress) -> None:
        """Count the env steps a replay server reports beyond what was counted of it."""
        key = f"{server}.{progress.incarnation}"
        seen = self._seen.get(key, 0)
        if progress.env_steps > seen:
            self.env_steps += progress.env_steps - seen
            self._seen[key] = progress.env_steps
            self._refresh_hard_targets()
            while len(self._seen) > 64:  # old incarnations: forgotten, bounded
                self._seen.pop(next(iter(self._seen)))

    def wants(self, name: str) -> bool:
        """Whether network `name` learns now: its agent trains it in this phase, and its
        table has a ratio."""
        return (self.agent.learns_now(name, self.phase, self.config)
                and updates_per_env_step(self.config.learner, self.update_steps[name].table) > 0)

    def train(self, name: str, batch: Batch) -> Figures:
        """One update of network `name`; FloatingPointError (counted in `skipped`) when the batch
        diverged, and the step was not taken."""
        learner = self.update_steps[name]
        try:
            figures = learner.update(batch)
        except FloatingPointError:
            self.skipped += 1
            raise
        self._since_broadcast += 1
        return Figures(name, figures["loss"], figures["mean_q"], figures["mean_target"],
                       figures["grad_norm"], figures["updates"], figures["td_errors"])

    def _refresh_hard_targets(self) -> None:
        if self.config.learner.target_update != "hard":
            return
        every = self.config.learner.target_every_env_steps
        for name, learner in self.update_steps.items():
            if self.env_steps >= self._next_copy[name]:
                learner.copy_target()
                self._next_copy[name] = (self.env_steps // every + 1) * every

    # --- schedule and parameters ---------------------------------------------------------
    @property
    def phase(self) -> int:
        return 1 if self.env_steps < self.phase1_steps else 2

    @property
    def epsilon(self) -> float:
        """What the actors explore with: h-DQN's epsilon2, or flat DQN's epsilon."""
        return float(self.schedule(self.env_steps))

    @property
    def updates(self) -> int:
        return sum(learner.updates for learner in self.update_steps.values())

    def broadcast_due(self) -> bool:
        return self._since_broadcast >= self.config.learner.broadcast_every

    def params(self, sender: Sender) -> Params:
        """The next parameter message (a new version)."""
        self.version += 1
        self._since_broadcast = 0
        networks = {name: learner.online for name, learner in self.update_steps.items()}
        return Params(sender, self.version,
                      pack_networks(networks, self.config.learner.broadcast_dtype),
                      epsilon=self.epsilon, phase=self.phase, env_steps=self.env_steps,
                      updates=self.updates)

    # --- checkpoints -------------------------------------------------------------------
    def checkpoint_due(self) -> bool:
        every = self.config.learner.checkpoint_every_s
        return every > 0 and self.clock() - self._last_checkpoint >= every

    def checkpoint_state(self) -> dict[str, Any]:
        """The keyword arguments of `save_checkpoint`."""
        self._last_checkpoint = self.clock()
        counters = {"env_steps": self.env_steps, "param_version": self.version,
                    **{f"{name}_updates": learner.updates
                       for name, learner in self.update_steps.items()},
                    **{f"{_SEEN}{key}": seen for key, seen in self._seen.items()}}
        return {"networks": {name: learner.state_dict()
                             for name, learner in self.update_steps.items()},
                "counters": counters,
                "schedule": {"phase": self.phase, "epsilon": self.epsilon},
                "config": to_dict(self.config), "goal_names": self.domain.goal_names}

    def resume(self, state: Mapping[str, Any]) -> None:
        """Carry on from a checkpoint that `check_fits` accepted for this run."""
        for name, learner in self.update_steps.items():
            learner.load_state_dict(state["networks"][name])
        counters = state["counters"]
        self.env_steps = int(counters["env_steps"])
        self.version = int(counters["param_version"])
        self._seen = {key[len(_SEEN):]: int(value) for key, value in counters.items()
                      if key.startswith(_SEEN)}
        every = self.config.learner.target_every_env_steps
        self._next_copy = {name: (self.env_steps // every + 1) * every
                           for name in self.update_steps}

    # --- observability -------------------------------------------------------------------
    def counters(self) -> dict[str, Any]:
        counters: dict[str, Any] = {
            "agent": self.agent.name, "updates": self.updates, "param_version": self.version,
            "env_steps": self.env_steps, "phase": self.phase,
            "epsilon": round(self.epsilon, 4), "skipped_batches": self.skipped}
        for name, learner in self.update_steps.items():
            counters[f"{name}_updates"] = learner.updates
            counters[f"{name}_target_copies"] = learner.target_copies
        return counters

    def progress_scalars(self) -> dict[str, float]:
        """learner/* scalars: cumulative updates per network, version, schedule, experience."""
        values = {f"learner/{name}_updates": float(learner.updates)
                  for name, learner in self.update_steps.items()}
        values.update({"learner/param_version": float(self.version),
                       "learner/epsilon": self.epsilon,
                       "learner/env_steps": float(self.env_steps)})
        return values


class EpisodeStats:
    """The actors' per-episode statistics, gathered (bounded) and summarised for the metrics."""

    KEYS = ("extrinsic_return", "steps", "goals_chosen", "goals_reached")

    def __init__(self, goal_names: tuple[str, ...], events: tuple[str, ...]) -> None:
        self.goal_names, self.events = goal_names, events
        self._episodes: list[dict[str, float]] = []

    def add(self, values: Mapping[str, float]) -> None:
        if len(self._episodes) < MAX_EPISODE_STATS:
            self._episodes.append(dict(values))

    def summarise(self, version: int) -> dict[str, float]:
        """actors/* and goals/* scalars of the episodes since the last call ({} if none)."""
        episodes, self._episodes = self._episodes, []
        if not episodes:
            return {}
        values = {f"actors/{key}": float(np.mean([e.get(key, 0.0) for e in episodes]))
                  for key in (*self.KEYS, *self.events)}
        values["actors/episodes"] = float(len(episodes))
        values["actors/param_lag"] = float(np.mean([version - e.get("param_version", 0.0)
                                                    for e in episodes]))
        for goal, name in enumerate(self.goal_names):
            chosen = sum(e.get(f"chosen_{goal}", 0.0) for e in episodes)
            reached = sum(e.get(f"reached_{goal}", 0.0) for e in episodes)
            values[f"goals/chosen/{name}"] = chosen
            explored = [e[f"epsilon1_{goal}"] for e in episodes if f"epsilon1_{goal}" in e]
            if explored:
                values[f"goals/epsilon1/{name}"] = float(np.mean(explored))
            if chosen:
                values[f"goals/success/{name}"] = reached / chosen
        return values
