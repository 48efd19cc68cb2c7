"""Domains: everything the loop, the actors, the replay server and the learner know of a game.

A `Domain` makes the environment (gymnasium API; observations are uint8 states of
`shapes.state`), names the goals, makes the internal critic that judges them, builds each
goal's mask (the controller's extra channel) from a state, and picks the networks that fit its
frames. Nothing outside a domain's package knows which game is played: `make_domain(config)`
is the one place that maps `run.domain` to a package, imported only when chosen.

Torch is imported by the methods that need it, not by the modules: the replay server builds a
domain for its shapes alone and stores bytes, so it never loads torch (2 CPU-seconds and
about 220 MB a start).
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from hdqn.common.config import Config
from hdqn.common.transport.messages import Shapes

if TYPE_CHECKING:
    import torch
    from torch import nn

    from hdqn.common.algo.loop import Critic
    from hdqn.common.model.networks import ControllerQ, StateQ

DOMAINS = {"montezuma": "hdqn.common.domains.montezuma",
           "minigrid": "hdqn.common.domains.minigrid"}

Box = tuple[int, int, int, int]  # top, left, bottom, right (exclusive), in rendered pixels


class Domain(abc.ABC):
    """One game as h-DQN sees it."""

    name: str
    goal_names: tuple[str, ...]
    shapes: Shapes
    pixel_scale: float  # a frame's uint8 values times this are the network's input
    hidden: int  # units of the torso's last layer
    reward_scale: float  # the extrinsic reward is learnt from times this
    max_option_steps: int  # an option that runs this long ends unreached; 0: no limit
    events: tuple[str, ...]  # critic events counted per episode in the metrics

    @abc.abstractmethod
    def make_env(self, seed: int | None = None) -> Any:
        """A new environment; `seed` applies to its first reset."""

    @abc.abstractmethod
    def make_critic(self) -> Critic:
        """A new internal critic for one environment."""

    @abc.abstractmethod
    def torso(self, in_channels: int) -> nn.Sequential:
        """The layers from the input channels to the `hidden` features."""

    @abc.abstractmethod
    def goal_masks(self, state: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """uint8 0/1 (B, H, W): each goal's mask in its state (B, stack, *frame)."""

    def static_goal_masks(self) -> np.ndarray | None:
        """(n_goals, H, W) when a goal's mask never depends on the state (a fast path for
        acting), else None."""
        return None

    @abc.abstractmethod
    def render(self, env: Any) -> np.ndarray:
        """The RGB picture of the environment's last reset or step (for videos)."""

    @abc.abstractmethod
    def goal_box(self, env: Any, goal: int) -> Box | None:
        """Where goal `goal` is in `render(env)`, or None when it is nowhere to be seen."""

    def controller_network(self) -> ControllerQ:
        """Q1(s, a; g)."""
        from hdqn.common.model.networks import ControllerQ

        return ControllerQ(self.torso, self._state_channels, self.shapes.n_actions,
                           self.pixel_scale, self.hidden)

    def state_network(self, n_outputs: int) -> StateQ:
        """Q2(s, g) with n_goals outputs; flat DQN's Q(s, a) with n_actions."""
        from hdqn.common.model.networks import StateQ

        return StateQ(self.torso, self._state_channels, n_outputs, self.pixel_scale,
                      self.hidden)

    @property
    def _state_channels(self) -> int:
        frame = self.shapes.frame
        return self.shapes.stack * (frame[0] if len(frame) == 3 else 1)

    @property
    def n_goals(self) -> int:
        return len(self.goal_names)

    def goal_index(self, name: str) -> int:
        if name not in self.goal_names:
            raise KeyError(f"no goal named {name!r}; goals are {', '.join(self.goal_names)}")
        return self.goal_names.index(name)


class FirstResetSeed:
    """The seed an env was built with, for its first reset only: gymnasium keeps an env's RNG
    going across later resets, and a seed passed to reset itself wins."""

    def __init__(self, seed: int | None) -> None:
        self._pending = seed

    def take(self, seed: int | None) -> int | None:
        """The seed for this reset."""
        chosen = self._pending if seed is None else seed
        self._pending = None
        return chosen


class GoalTable:
    """An array indexed by goal (each goal's mask, or the planes it selects), looked up as a
    tensor on the device of the goals asked for."""

    def __init__(self, array: np.ndarray) -> None:
        self.array = array
        self._on: dict[torch.device, torch.Tensor] = {}

    def __call__(self, goals: torch.Tensor) -> torch.Tensor:
        import torch

        table = self._on.get(goals.device)
        if table is None:
            table = self._on[goals.device] = torch.from_numpy(np.array(self.array)).to(
                goals.device)
        return table[goals]


def make_domain(config: Config) -> Domain:
    """The domain `run.domain` names, set up from its config section."""
    module = importlib.import_module(DOMAINS[config.run.domain])
    return module.make(config)


def stack_states(states: Sequence[np.ndarray]) -> torch.Tensor:
    """A batch of the loop's states as one uint8 tensor (B, stack, *frame)."""
    import torch

    return torch.from_numpy(np.stack(states))
