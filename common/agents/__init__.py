"""Each agent defined once, after Acme's agent builders: the networks it acts and learns with,
the update step that trains each (and so the replay table it samples), its exploration
schedule, and the levels of Algorithm 1's loop it runs. The processes ask the agent of their
run (`agent_named`) and never branch on its name.

An agent is one module of this package that defines `AGENT`, an `Agent` whose `name` is the
module's name; `names()` finds every such module, so a new agent is a new file here.
"""

from __future__ import annotations

import functools
import importlib
import pkgutil
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from hdqn.common.algo.exploration import GoalEpsilon, LinearSchedule

# `hdqn.common.config` asks this package for the agents' names, so nothing here imports it (or
# the domains, which do): the config and the domain are typed `Any` in this interface.
Config = Domain = Any


@dataclass(frozen=True)
class Network:
    """What trains one network: its update step, which also says the table it samples
    ("controller": Q1(s, a; g) from D1 on intrinsic reward; "meta": Q2(s, g) from D2 on an
    option's F; "flat": Q(s, a) from D1 on the extrinsic reward)."""

    update: str


class Agent(ABC):
    name: str
    hierarchical: bool  # goals are entities: meta transitions go to D2, statistics per goal
    networks: Mapping[str, Network]  # by the names the learner broadcasts them under

    @abstractmethod
    def make_networks(self, domain: Domain) -> dict[str, nn.Module]:
        """The agent's networks, fresh, by the names of `networks`."""

    @abstractmethod
    def schedule(self, config: Config) -> LinearSchedule:
        """What the learner broadcasts as `epsilon`, by env step."""

    def phase1_steps(self, config: Config) -> int:
        """Env steps of a first phase (the controller's pre-training); 0: none."""
        return 0

    def learns_now(self, network: str, phase: int, config: Config) -> bool:
        """Whether `network` is trained in `phase`."""
        return True

    @abstractmethod
    def loop_levels(self, config: Config, domain: Domain, n_envs: int,
                    epsilon: Callable[[int], float],
                    epsilon1: GoalEpsilon | None) -> dict[str, Any]:
        """The hierarchical loop's critics, goals and exploration for this agent."""

    @abstractmethod
    def q_functions(self, domain: Domain, networks: Mapping[str, nn.Module]) -> Any:
        """The loop's Q-functions (`goal_values`, `action_values`) over `networks`."""


@functools.cache
def names() -> tuple[str, ...]:
    """Every agent of this package, by its module's name."""
    return tuple(sorted(info.name for info in pkgutil.iter_modules(__path__)
                        if not info.name.startswith("_")))


def agent_named(name: str) -> Agent:
    """The agent defined by module `name` of this package (ValueError when none is)."""
    if name not in names():
        raise ValueError(f"unknown agent {name!r}: expected one of {', '.join(names())}")
    agent = importlib.import_module(f"{__name__}.{name}").AGENT
    if agent.name != name:
        raise ValueError(f"agents/{name}.py defines an agent named {agent.name!r}")
    return agent
