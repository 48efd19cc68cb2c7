"""Algorithm 1 of Kulkarni et al. (2016), written once.

The meta-controller picks a goal epsilon2-greedily over Q2(s, .) among the goals the critic
allows; the controller acts epsilon1,g-greedily over Q1(s, .; g) until the internal critic says
the goal is reached, the episode ends, or the option has run `max_option_steps`; every step
yields a controller transition (for D1) and every finished option a meta transition
(s0, g, F, sN) (for D2). Learning is not done here: transitions go to a sink, which is a tabular
update in the paper's first experiment and an outgoing Zenoh segment in the distributed actor.

The loop drives a batch of environments in lock step so that the deep actor can batch its
network inference across them; the tabular experiment runs a batch of one. Flat DQN is this
loop with one goal that is never reached: an option is then an episode.

The batch steps in groups (`EnvBatch.groups`): while one group's environments step, which they
may do in other processes, the loop chooses the next group's actions (a pipeline). Each
environment still takes one step per `step()`, in the same order, with the same transitions; a
plain list of environments is one group stepped in place.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from hdqn.common.algo.exploration import GoalEpsilon, epsilon_greedy


class Assessment(NamedTuple):
    """The internal critic's verdict on one step."""

    intrinsic: float
    reached: bool
    events: tuple[str, ...] = ()


class Critic(Protocol):
    def reset(self, info: Mapping[str, Any]) -> None: ...

    def assess(self, goal: int, info: Mapping[str, Any], terminated: bool) -> Assessment: ...

    def available(self, info: Mapping[str, Any]) -> np.ndarray | None:
        """(n_goals,) bool: the goals the meta-controller may choose now; None: all of them."""
        ...


class QFunctions(Protocol):
    """Batched Q-values; only called for the members of a batch that act greedily."""

    def goal_values(self, states: Sequence[Any]) -> np.ndarray:  # (B, n_goals)
        ...

    def action_values(self, states: Sequence[Any], goals: np.ndarray) -> np.ndarray:  # (B, A)
        ...


StepResult = tuple[Any, float, bool, bool, Mapping[str, Any]]  # gymnasium's step()


@runtime_checkable
class EnvBatch(Protocol):
    """Environments stepped by groups: `step_async` starts one group's steps, `step_wait`
    returns the results of the oldest group started, so that the loop can choose a group's
    actions while another group steps."""

    groups: tuple[tuple[int, ...], ...]  # every index once; a group steps as one request

    def __len__(self) -> int: ...

    def reset(self, index: int, seed: int | None) -> tuple[Any, Mapping[str, Any]]:
        """Only for an environment with no step in flight."""
        ...

    def step_async(self, indices: Sequence[int], actions: Sequence[int]) -> None: ...

    def step_wait(self) -> list[StepResult]:
        """The results of the oldest `step_async`, in the order of its indices."""
        ...

    def close(self) -> None: ...


class InProcessEnvs:
    """A list of gymnasium environments as one group, stepped in place by `step_async`."""

    def __init__(self, envs: Sequence[Any]) -> None:
        self.envs = envs
        self.groups = (tuple(range(len(envs))),)
        self._results: deque[list[StepResult]] = deque(maxlen=1)  # one group, one in flight

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, index: int, seed: int | None) -> tuple[Any, Mapping[str, Any]]:
        return self.envs[index].reset(seed=seed)

    def step_async(self, indices: Sequence[int], actions: Sequence[int]) -> None:
        self._results.append([self.envs[index].step(int(action))
                              for index, action in zip(indices, actions, strict=True)])

    def step_wait(self) -> list[StepResult]:
        return self._results.popleft()

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass(frozen=True)
class ControllerTransition:
    """One controller step: (s, g, a, intrinsic, s') for D1, with what ends it."""

    env_index: int
    episode: int
    step: int  # index of the step within its episode, from 0
    state: Any
    goal: int
    action: int
    intrinsic: float  # the critic's reward
    extrinsic: float  # the game's reward
    next_state: Any
    goal_reached: bool
    terminal: bool
    truncated: bool

    @property
    def done(self) -> bool:
        """The controller's bootstrap ends where its option ends: goal reached or terminal."""
        return self.goal_reached or self.terminal


@dataclass(frozen=True)
class MetaTransition:
    """One whole option: (s0, g, F, sN) for D2."""

    env_index: int
    episode: int
    start_state: Any
    goal: int
    extrinsic_return: float  # F: extrinsic reward summed over the option
    end_state: Any
    terminal: bool
    steps: int  # N
    next_goals: np.ndarray  # (n_goals,) bool: the goals that may be chosen at end_state


@dataclass
class EpisodeSummary:
    env_index: int
    episode: int
    steps: int = 0
    extrinsic_return: float = 0.0
    goals_chosen: list[int] = field(default_factory=list)
    goals_reached: list[int] = field(default_factory=list)
    events: dict[str, int] = field(default_factory=dict)
    truncated: bool = False


class TransitionSink(Protocol):
    def controller_transition(self, transition: ControllerTransition) -> None: ...

    def meta_transition(self, transition: MetaTransition) -> None: ...

    def episode_end(self, summary: EpisodeSummary) -> None: ...


@dataclass
class _EnvState:
    observation: Any = None
    info: Mapping[str, Any] = field(default_factory=dict)
    goal: int = -1  # -1: the meta-controller must choose
    option_start: Any = None
    option_return: float = 0.0
    option_steps: int = 0
    step: int = 0
    summary: EpisodeSummary | None = None


class HierarchicalLoop:
    """Runs Algorithm 1 over `envs` (gymnasium environments, or an `EnvBatch`), one `step()`
    at a time.

    `schedule_step` is the step the exploration schedules read: by default the loop's own
    count; an actor of a distributed run passes the run's env steps, so that a resumed run or
    an attached actor goes on with the run's schedule rather than starting it again.
    """

    def __init__(self, envs: Sequence[Any] | EnvBatch, critics: Sequence[Critic], q: QFunctions,
                 n_goals: int, n_actions: int, epsilon2: Callable[[int], float],
                 epsilon1: GoalEpsilon, sink: TransitionSink, rng: np.random.Generator,
                 seed: int | None = None, max_option_steps: int = 0,
                 schedule_step: Callable[[], int] | None = None) -> None:
        if len(envs) != len(critics) or not envs:
            raise ValueError("one critic per environment, and at least one environment")
        self.envs, self.critics, self.q, self.sink, self.rng = envs, critics, q, sink, rng
        self.batch: EnvBatch = envs if isinstance(envs, EnvBatch) else InProcessEnvs(envs)
        self._in_flight: deque[tuple[tuple[int, ...], np.ndarray]] = deque()
        self.n_goals, self.n_actions = n_goals, n_actions
        self.epsilon2, self.epsilon1 = epsilon2, epsilon1
        self.max_option_steps = max_option_steps
        self.total_steps = 0
        self.schedule_step = schedule_step or (lambda: self.total_steps)
        self.episodes_started = 0
        self._seed = seed
        self._all_goals = np.ones(n_goals, bool)
        self._states = [_EnvState() for _ in range(len(envs))]
        for index in range(len(envs)):
            self._begin_episode(index, first=True)

    def _begin_episode(self, index: int, first: bool = False) -> None:
        # Seed each env once: gymnasium keeps its RNG going across later resets.
        seed = self._seed + index if first and self._seed is not None else None
        observation, info = self.batch.reset(index, seed)
        self.critics[index].reset(info)
        self._states[index] = _EnvState(
            observation=observation, info=info,
            summary=EpisodeSummary(env_index=index, episode=self.episodes_started))
        self.episodes_started += 1

    def _available(self, index: int, info: Mapping[str, Any]) -> np.ndarray | None:
        return self.critics[index].available(info)

    def _choose_goals(self, group: tuple[int, ...]) -> None:
        rows = [i for i in group if self._states[i].goal < 0]
        if not rows:
            return
        masks = [self._available(i, self._states[i].info) for i in rows]
        allowed = None if all(m is None for m in masks) else np.stack(
            [self._all_goals if m is None else m for m in masks])
        eps = np.full(len(rows), self.epsilon2(self.schedule_step()))
        goals = epsilon_greedy(
            self.rng, eps, self.n_goals,
            lambda greedy: self.q.goal_values([self._states[rows[g]].observation
                                               for g in greedy]), allowed)
        for row, goal in zip(rows, goals, strict=True):
            st = self._states[row]
            st.goal, st.option_start = int(goal), st.observation
            st.option_return, st.option_steps = 0.0, 0
            st.summary.goals_chosen.append(int(goal))

    def _choose_actions(self, group: tuple[int, ...]) -> np.ndarray:
        goals = np.array([self._states[i].goal for i in group])
        step = self.schedule_step()
        eps = np.array([self.epsilon1.value(int(g), step) for g in goals])
        return epsilon_greedy(
            self.rng, eps, self.n_actions,
            lambda greedy: self.q.action_values([self._states[group[g]].observation
                                                 for g in greedy], goals[greedy]))

    def _send(self, group: tuple[int, ...]) -> None:
        """Choose the group's goals and actions and start its steps."""
        self._choose_goals(group)
        actions = self._choose_actions(group)
        self.batch.step_async(group, actions)
        self._in_flight.append((group, actions))

    def _collect(self) -> int:
        """Finish the oldest group's steps; returns the number of episodes ended."""
        group, actions = self._in_flight.popleft()
        results = self.batch.step_wait()
        ended = 0
        for index, action, result in zip(group, actions, results, strict=True):
            ended += self._advance(index, int(action), result)
        self.total_steps += len(group)
        return ended

    def step(self) -> int:
        """One environment step in every environment; returns the number of episodes ended.

        With groups A and B, A is in flight between calls: send B, collect A, send A,
        collect B. The transitions reach the sink in the order of the environments."""
        groups = self.batch.groups
        if len(self._in_flight) < len(groups) - 1:  # the first call fills the pipeline
            for group in groups[:-1]:
                self._send(group)
        ended = 0
        for position in range(len(groups)):
            self._send(groups[position - 1])
            ended += self._collect()
        return ended

    def _advance(self, index: int, action: int, result: StepResult) -> int:
        st = self._states[index]
        next_observation, extrinsic, terminated, truncated, info = result
        verdict = self.critics[index].assess(st.goal, info, terminated)
        self.sink.controller_transition(ControllerTransition(
            env_index=index, episode=st.summary.episode, step=st.step, state=st.observation,
            goal=st.goal, action=action, intrinsic=float(verdict.intrinsic),
            extrinsic=float(extrinsic), next_state=next_observation,
            goal_reached=bool(verdict.reached), terminal=bool(terminated),
            truncated=bool(truncated)))
        st.option_return += float(extrinsic)
        st.option_steps += 1
        st.step += 1
        summary = st.summary
        summary.steps += 1
        summary.extrinsic_return += float(extrinsic)
        for event in verdict.events:
            summary.events[event] = summary.events.get(event, 0) + 1
        episode_over = terminated or truncated
        out_of_time = 0 < self.max_option_steps <= st.option_steps
        if verdict.reached or episode_over or out_of_time:
            next_goals = self._available(index, info)
            self.sink.meta_transition(MetaTransition(
                env_index=index, episode=summary.episode, start_state=st.option_start,
                goal=st.goal, extrinsic_return=st.option_return, end_state=next_observation,
                terminal=bool(terminated), steps=st.option_steps,
                next_goals=self._all_goals if next_goals is None else next_goals))
            self.epsilon1.record(st.goal, verdict.reached)
            if verdict.reached:
                summary.goals_reached.append(st.goal)
            st.goal = -1
        st.observation, st.info = next_observation, info
        if episode_over:
            summary.truncated = bool(truncated and not terminated)
            self.sink.episode_end(summary)
            self._begin_episode(index)
            return 1
        return 0

    def run(self, *, max_steps: int | None = None, max_episodes: int | None = None) -> None:
        """Step until either bound is met (at least one bound is required)."""
        if max_steps is None and max_episodes is None:
            raise ValueError("give max_steps or max_episodes: every loop is bounded")
        steps = episodes = 0
        while (max_steps is None or steps < max_steps) and (
                max_episodes is None or episodes < max_episodes):
            episodes += self.step()
            steps += len(self.envs)

    def close(self) -> None:
        """Close the environments (and end their worker processes, if any)."""
        self.batch.close()


class TaskCritic:
    """Flat DQN's one goal, the task itself: never reached, no intrinsic reward, so an option
    lasts an episode. The events it reports are the environment's (`info["events"]`)."""

    def reset(self, info: Mapping[str, Any]) -> None:
        """Nothing to remember."""

    def assess(self, goal: int, info: Mapping[str, Any], terminated: bool) -> Assessment:
        return Assessment(0.0, False, tuple(info.get("events", ())))

    def available(self, info: Mapping[str, Any]) -> None:
        return None
