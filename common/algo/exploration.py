"""Exploration in Algorithm 1: epsilon-greedy choices, schedules, and epsilon1 per goal."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Protocol

import numpy as np


class LinearSchedule:
    """`start` for `hold` steps, then linear to `end` over `steps` steps, then `end`."""

    def __init__(self, start: float, end: float, steps: int, hold: int = 0) -> None:
        if steps < 1:
            raise ValueError(f"a schedule needs at least one annealing step, got {steps}")
        self.start, self.end, self.steps, self.hold = start, end, steps, hold

    def __call__(self, step: int) -> float:
        fraction = min(max(step - self.hold, 0) / self.steps, 1.0)
        return self.start + fraction * (self.end - self.start)


class GoalEpsilon(Protocol):
    """epsilon1,g: the controller's exploration for goal g."""

    def value(self, goal: int, step: int) -> float: ...

    def record(self, goal: int, reached: bool) -> None: ...


class AnnealedGoalEpsilon:
    """The same schedule for every goal (the paper's first experiment, evaluation, flat DQN)."""

    def __init__(self, schedule: Callable[[int], float]) -> None:
        self.schedule = schedule

    def value(self, goal: int, step: int) -> float:
        return self.schedule(step)

    def record(self, goal: int, reached: bool) -> None:
        """The schedule ignores outcomes."""


class AdaptiveGoalEpsilon:
    """The authors' rule: epsilon1,g = 1 - min(1 - floor, successes / attempts), over a window.

    A goal not yet attempted explores fully. The window (a bounded deque per goal) lets epsilon
    rise again for a goal the controller stops reaching.
    """

    def __init__(self, n_goals: int, window: int, floor: float = 0.1) -> None:
        self.floor = floor
        self.outcomes = [deque(maxlen=window) for _ in range(n_goals)]
        self.successes = [0] * n_goals  # in the window, kept as outcomes come and go

    def success_rate(self, goal: int) -> float:
        recent = self.outcomes[goal]
        return self.successes[goal] / len(recent) if recent else 0.0

    def value(self, goal: int, step: int) -> float:
        return 1.0 - min(1.0 - self.floor, self.success_rate(goal))

    def record(self, goal: int, reached: bool) -> None:
        recent = self.outcomes[goal]
        if len(recent) == recent.maxlen:
            self.successes[goal] -= recent[0]
        recent.append(bool(reached))
        self.successes[goal] += bool(reached)


class CappedGoalEpsilon:
    """The lower of two rules: an adaptive epsilon1 capped by a schedule, so that a goal that
    is hard at first (and so never succeeds) still explores less as training goes on."""

    def __init__(self, adaptive: AdaptiveGoalEpsilon, cap: Callable[[int], float]) -> None:
        self.adaptive, self.cap = adaptive, cap

    def value(self, goal: int, step: int) -> float:
        return min(self.adaptive.value(goal, step), self.cap(step))

    def record(self, goal: int, reached: bool) -> None:
        self.adaptive.record(goal, reached)


def epsilon_greedy(rng: np.random.Generator, epsilons: np.ndarray, n_choices: int,
                   values: Callable[[np.ndarray], np.ndarray],
                   allowed: np.ndarray | None = None) -> np.ndarray:
    """Algorithm 2 for a batch: random with probability epsilon, else argmax of Q.

    `values(rows)` is asked only for the rows that act greedily, so exploring members cost no
    inference. `allowed` (B, n_choices) bool restricts both the random and the greedy choice of
    each row to its allowed choices. Ties in the argmax are broken uniformly at random (a fresh
    table is all ties).
    """
    explore = rng.random(len(epsilons)) < epsilons
    if allowed is None:
        choices = rng.integers(n_choices, size=len(epsilons))
    else:
        choices = np.argmax(np.where(allowed, rng.random(allowed.shape), -1.0), axis=1)
    greedy_rows = np.flatnonzero(~explore)
    if greedy_rows.size:
        q = np.asarray(values(greedy_rows), dtype=np.float64)
        if q.shape != (greedy_rows.size, n_choices):
            raise ValueError(f"Q-values of shape {q.shape}, expected "
                             f"({greedy_rows.size}, {n_choices})")
        if allowed is not None:
            q = np.where(allowed[greedy_rows], q, -np.inf)
        best = q == q.max(axis=1, keepdims=True)
        choices[greedy_rows] = np.argmax(best * rng.random(q.shape), axis=1)
    return choices
