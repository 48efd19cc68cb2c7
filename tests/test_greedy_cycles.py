"""The greedy-cycle finder of bench/greedy_cycles.py on a real MiniGrid layout: a policy that
turns left for ever cycles in 4 steps, one that walks into a wall in 1, one that makes
progress does not cycle."""

from __future__ import annotations

from minigrid.core.actions import Actions

from bench.greedy_cycles import Cycle, CycleWatch
from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary
from hdqn.common.config import load_config
from hdqn.common.domains import make_domain


def _episode(actions: list[Actions], goal: int = 0) -> Cycle | None:
    domain = make_domain(load_config(None, ["run.domain=minigrid",
                                            "minigrid.env_id=MiniGrid-DoorKey-5x5-v0"]))
    env = domain.make_env(seed=3)
    watch = CycleWatch(domain, flat=False)
    watch.watch([env])
    state, _ = env.reset()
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
