"""The greedy-cycle finder of bench/greedy_cycles.py on a real MiniGrid layout: a policy that
turns left for ever cycles in 4 steps, one that walks into a wall in 1, one that makes
progress does not cycle; and an option that ran out of time is told from one that reached its
goal, so that a meta-controller choosing the same goal again is counted."""

from __future__ import annotations

import numpy as np
from minigrid.core.actions import Actions

from bench.greedy_cycles import Cycle, CycleWatch, chosen_again
from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary, MetaTransition
from hdqn.common.config import load_config
from hdqn.common.domains import make_domain


def _watched_env() -> tuple[object, CycleWatch, np.ndarray]:
    """A DoorKey-5x5 environment, a CycleWatch on it, and its first observation."""
    domain = make_domain(load_config(None, ["run.domain=minigrid",
                                            "minigrid.env_id=MiniGrid-DoorKey-5x5-v0"]))
    env = domain.make_env(seed=3)
    watch = CycleWatch(domain, flat=False)
    watch.watch([env])
    state, _ = env.reset()
    return env, watch, state


def _episode(actions: list[Actions], goal: int = 0) -> Cycle | None:
    env, watch, state = _watched_env()
    for step, action in enumerate(actions):
        chosen = env.unwrapped.actions.index(action)
        next_state, reward, terminated, truncated, _ = env.step(chosen)
        watch.controller_transition(ControllerTransition(
            env_index=0, episode=0, step=step, state=state, goal=goal, action=chosen,
            intrinsic=0.0, extrinsic=float(reward), next_state=next_state, goal_reached=False,
            terminal=terminated, truncated=truncated))
        state = next_state
    watch.episode_end(EpisodeSummary(env_index=0, episode=0, steps=len(actions)))
    return watch.cycles[0]


def test_turning_on_the_spot_is_a_cycle_of_four_steps_in_the_option_it_happens_in() -> None:
    assert _episode([Actions.left] * 9, goal=1) == Cycle(start=0, length=4, goal=1)


def test_a_step_that_changes_nothing_is_a_cycle_of_one() -> None:
    into_wall = [Actions.forward] * 6  # the 5x5 room is 3 cells wide: a wall comes first
    cycle = _episode(into_wall)
    assert cycle is not None and cycle.length == 1


def test_new_states_only_is_no_cycle() -> None:
    assert _episode([Actions.left, Actions.forward, Actions.right]) is None


def _options(plan: list[tuple[int, bool]], truncated: bool = False) -> list[tuple[int, bool]]:
    """The options CycleWatch records for an episode of options (goal, reached), each of one
    step; `truncated`: the episode's limit ends the last step."""
    env, watch, state = _watched_env()
    n_goals = watch.domain.n_goals
    for step, (goal, reached) in enumerate(plan):
        next_state, reward, terminated, _, _ = env.step(env.unwrapped.actions.index(Actions.left))
        watch.controller_transition(ControllerTransition(
            env_index=0, episode=0, step=step, state=state, goal=goal, action=0,
            intrinsic=float(reached), extrinsic=float(reward), next_state=next_state,
            goal_reached=reached, terminal=terminated,
            truncated=truncated and step == len(plan) - 1))
        watch.meta_transition(MetaTransition(
            env_index=0, episode=0, start_state=state, goal=goal, extrinsic_return=0.0,
            end_state=next_state, terminal=terminated, steps=1,
            next_goals=np.ones(n_goals, bool)))
        state = next_state
    watch.episode_end(EpisodeSummary(env_index=0, episode=0, steps=len(plan),
                                     truncated=truncated))
    return watch.options[0]


def test_the_meta_controller_choosing_a_goal_again_after_its_option_ran_out_is_counted() -> None:
    options = _options([(1, True), (2, False), (2, False), (2, False), (0, True)])
    assert options == [(1, False), (2, True), (2, True), (2, True), (0, False)]
    assert chosen_again(options) == 2  # the second and third option of goal 2


def test_an_option_the_episode_limit_cut_short_did_not_run_out_of_time() -> None:
    options = _options([(2, False), (2, False)], truncated=True)
    assert options == [(2, True), (2, False)]
    assert chosen_again(options) == 1
