"""Each agent is defined once, in one file of common/agents/: the processes ask it, never
branch on its name, and a new agent is a new file there."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest
import torch

from hdqn.actors.policy import make_loop, make_networks
from hdqn.common import agents
from hdqn.common.config import ConfigError, load_config
from hdqn.common.domains import make_domain
from hdqn.learner.core import Learner

ROOT = Path(__file__).resolve().parents[1]
NEW_AGENT = '''
"""Flat DQN that never explores beyond 5%: an agent defined by this one file."""
from hdqn.common.agents.dqn import FlatDQN
from hdqn.common.algo.exploration import LinearSchedule


class CautiousDQN(FlatDQN):
    name = "cautious_dqn"

    def schedule(self, config):
        return LinearSchedule(0.05, 0.05, 1)


AGENT = CautiousDQN()
'''


class Collected:
    def __init__(self) -> None:
        self.steps = self.options = self.episodes = 0

    def controller_transition(self, transition) -> None:
        self.steps += 1

    def meta_transition(self, transition) -> None:
        self.options += 1

    def episode_end(self, summary) -> None:
        self.episodes += 1


@pytest.fixture
def one_more_agent(tmp_path, monkeypatch):
    (tmp_path / "cautious_dqn.py").write_text(NEW_AGENT)
    monkeypatch.setattr(agents, "__path__", [*agents.__path__, str(tmp_path)])
    agents.names.cache_clear()
    yield "cautious_dqn"
    sys.modules.pop("hdqn.common.agents.cautious_dqn", None)
    agents.names.cache_clear()


def test_a_new_agent_is_one_new_file_and_every_part_takes_it(one_more_agent):
    config = load_config(None, [f"run.agent={one_more_agent}", "run.domain=minigrid"], "test")
    domain = make_domain(config)
    learner = Learner(config, domain, torch.device("cpu"))
    assert set(learner.update_steps) == {"q"} and learner.epsilon == pytest.approx(0.05)
    agent = agents.agent_named(one_more_agent)
    sink = Collected()
    loop = make_loop(config, domain, make_networks(agent, domain), sink,
                     lambda _step: learner.epsilon, seed=0, n_envs=2)
    try:
        loop.run(max_steps=60)
    finally:
        loop.close()
    assert sink.steps == 60


def test_the_agents_are_the_modules_of_the_package_and_others_are_refused():
    assert agents.names() == ("dqn", "hdqn")
    assert agents.agent_named("hdqn").hierarchical and not agents.agent_named("dqn").hierarchical
    with pytest.raises(ConfigError, match=r"run\.agent: expected one of dqn, hdqn, got 'ppo'"):
        load_config(overrides=["run.agent=ppo"])


def test_no_process_branches_on_the_agents_name():
    names = set(agents.names())
    found = []
    for folder in ("actors", "learner", "replay_server", "common/commands", "common/algo",
                   "common/model", "common/transport"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Compare) and any(
                        isinstance(part, ast.Constant) and part.value in names
                        for part in (node.left, *node.comparators)):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert found == []
