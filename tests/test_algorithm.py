"""Algorithm 1: what the loop emits, and the exploration rules it follows."""

import numpy as np
import pytest

from hdqn.common.algo.exploration import (
    AdaptiveGoalEpsilon,
    AnnealedGoalEpsilon,
    CappedGoalEpsilon,
    LinearSchedule,
    epsilon_greedy,
)
from hdqn.common.algo.loop import Assessment, HierarchicalLoop, TaskCritic


class Corridor:
    """Deterministic 1-D corridor: action 1 moves right, 0 left; position 9 ends the episode."""

    def reset(self, seed=None):
        self.position = 0
        return self.position, {"position": 0}

    def step(self, action):
        self.position = max(0, self.position + (1 if action == 1 else -1))
        terminated = self.position == 9
        return self.position, float(terminated), terminated, False, {"position": self.position}


class PositionCritic:
    """Goal g is reached at position 3 * (g + 1); `excluded` goals may never be chosen."""

    def __init__(self, excluded=()):
        self.excluded = excluded

    def reset(self, info):
        self.resets = getattr(self, "resets", 0) + 1

    def assess(self, goal, info, terminated):
        reached = info["position"] == 3 * (goal + 1)
        return Assessment(1.0 if reached else 0.0, reached, ("hit",) if reached else ())

    def available(self, info):
        if not self.excluded:
            return None
        return np.array([goal not in self.excluded for goal in range(3)])


class AlwaysRight:
    def goal_values(self, states):
        return np.tile([3.0, 2.0, 1.0], (len(states), 1))  # greedy goal: 0

    def action_values(self, states, goals):
        return np.tile([0.0, 1.0], (len(states), 1))


class Recorder:
    def __init__(self):
        self.controller, self.meta, self.episodes = [], [], []

    def controller_transition(self, t):
        self.controller.append(t)

    def meta_transition(self, t):
        self.meta.append(t)

    def episode_end(self, summary):
        self.episodes.append(summary)


def greedy_loop(sink, envs=1, excluded=(), epsilon2=0.0, max_option_steps=0):
    return HierarchicalLoop([Corridor() for _ in range(envs)],
                            [PositionCritic(excluded) for _ in range(envs)], AlwaysRight(), 3, 2,
                            epsilon2=lambda step: epsilon2,
                            epsilon1=AnnealedGoalEpsilon(lambda step: 0.0), sink=sink,
                            rng=np.random.default_rng(0), max_option_steps=max_option_steps)


def test_controller_transition_every_step_and_meta_transition_per_option():
    sink = Recorder()
    loop = greedy_loop(sink)
    loop.run(max_episodes=1)
    # Greedy goal 0 (position 3) is reached after 3 steps; then the goal stays 0 and position 3
    # is never seen again while walking right, so the option runs until the episode ends at 9.
    assert len(sink.controller) == 9
    assert [t.step for t in sink.controller] == list(range(9))
    assert [(m.start_state, m.end_state, m.steps) for m in sink.meta] == [(0, 3, 3), (3, 9, 6)]
    assert sink.meta[-1].terminal and not sink.meta[0].terminal
    assert sink.meta[-1].extrinsic_return == 1.0 and sink.meta[0].extrinsic_return == 0.0
    assert sink.episodes[0].extrinsic_return == 1.0
    assert sink.episodes[0].goals_chosen == [0, 0] and sink.episodes[0].goals_reached == [0]


def test_meta_start_state_is_the_option_start_not_its_end():
    sink = Recorder()
    greedy_loop(sink).run(max_episodes=3)
    for meta in sink.meta:
        assert meta.start_state != meta.end_state
        first = next(t for t in sink.controller
                     if t.episode == meta.episode and t.state == meta.start_state)
        assert first.goal == meta.goal


def test_controller_done_flags_follow_the_critic_and_the_end():
    sink = Recorder()
    greedy_loop(sink).run(max_episodes=1)
    flags = [(t.next_state, t.intrinsic, t.done, t.goal_reached, t.terminal)
             for t in sink.controller]
    assert flags[2] == (3, 1.0, True, True, False)
    assert flags[-1] == (9, 0.0, True, False, True)
    assert not any(done for _, _, done, _, _ in flags[3:-1])


def test_goals_the_critic_excludes_are_never_chosen_and_each_option_says_what_is_allowed_next():
    sink = Recorder()
    greedy_loop(sink, excluded=(0,), epsilon2=0.5).run(max_episodes=20)
    chosen = [goal for summary in sink.episodes for goal in summary.goals_chosen]
    assert 0 not in chosen and {1, 2} <= set(chosen)  # random and greedy picks alike
    assert all(m.next_goals.tolist() == [False, True, True] for m in sink.meta)
    everything = Recorder()
    greedy_loop(everything).run(max_episodes=1)
    assert all(m.next_goals.all() for m in everything.meta)


def test_an_option_past_its_step_limit_ends_unreached_without_ending_the_episode():
    sink = Recorder()
    greedy_loop(sink, max_option_steps=2).run(max_episodes=1)
    assert [m.steps for m in sink.meta] == [2, 1, 2, 2, 2]  # reached at 3; the rest time out
    assert [m.terminal for m in sink.meta] == [False] * 4 + [True]
    assert not any(t.done for t in sink.controller[:-1] if not t.goal_reached)


def test_flat_dqn_is_the_loop_with_one_goal_that_is_never_reached():
    sink = Recorder()
    loop = HierarchicalLoop([Corridor()], [TaskCritic()], AlwaysRight(), 1, 2,
                            epsilon2=lambda step: 1.0,
                            epsilon1=AnnealedGoalEpsilon(lambda step: 0.0), sink=sink,
                            rng=np.random.default_rng(0))
    loop.run(max_episodes=2)
    assert [m.steps for m in sink.meta] == [9, 9]  # an option is an episode
    assert not any(t.goal_reached for t in sink.controller)
    assert {t.intrinsic for t in sink.controller} == {0.0}


def test_batched_envs_each_get_their_own_episodes():
    sink = Recorder()
    loop = greedy_loop(sink, envs=3)
    loop.run(max_steps=27)
    assert loop.total_steps == 27
    assert sorted(s.episode for s in sink.episodes) == [0, 1, 2]
    assert {s.env_index for s in sink.episodes} == {0, 1, 2}


def test_run_requires_a_bound():
    with pytest.raises(ValueError, match="bounded"):
        greedy_loop(Recorder()).run()


@pytest.mark.parametrize("epsilon", [0.0, 0.1, 0.5, 1.0])
def test_epsilon_greedy_acts_greedily_with_probability_one_minus_epsilon(epsilon):
    rng = np.random.default_rng(42)
    n, actions = 20_000, 4
    q = np.array([0.0, 5.0, 1.0, 2.0])
    choices = epsilon_greedy(rng, np.full(n, epsilon), actions,
                             lambda rows: np.tile(q, (len(rows), 1)))
    expected_greedy = 1 - epsilon + epsilon / actions
    assert abs((choices == 1).mean() - expected_greedy) < 0.015
    if epsilon == 1.0:
        assert abs((choices == 0).mean() - 0.25) < 0.015


def test_epsilon_greedy_asks_q_only_for_greedy_rows_and_breaks_ties_randomly():
    rng = np.random.default_rng(0)
    asked = []

    def values(rows):
        asked.append(len(rows))
        return np.zeros((len(rows), 3))

    choices = epsilon_greedy(rng, np.full(3000, 0.5), 3, values)
    assert 1300 < asked[0] < 1700
    counts = np.bincount(choices, minlength=3) / 3000
    assert np.all(np.abs(counts - 1 / 3) < 0.04)


def test_linear_schedule_holds_then_anneals():
    schedule = LinearSchedule(1.0, 0.1, steps=100, hold=50)
    assert schedule(0) == schedule(50) == 1.0
    assert schedule(100) == pytest.approx(0.55)
    assert schedule(150) == schedule(10_000) == pytest.approx(0.1)


def test_adaptive_epsilon_is_the_authors_rule_over_a_window():
    eps = AdaptiveGoalEpsilon(n_goals=2, window=10, floor=0.1)
    assert eps.value(0, 0) == 1.0  # never attempted: explore fully
    for reached in [True] * 3 + [False] * 7:
        eps.record(0, reached)
    assert eps.value(0, 0) == pytest.approx(0.7)
    for _ in range(10):
        eps.record(0, True)
    assert eps.value(0, 0) == pytest.approx(0.1)  # 1 - min(0.9, 1.0)
    for _ in range(10):
        eps.record(0, False)
    assert eps.value(0, 0) == 1.0  # the window forgets old successes
    assert eps.value(1, 0) == 1.0


def test_a_capped_adaptive_epsilon_takes_the_lower_of_the_rule_and_the_schedule():
    eps = CappedGoalEpsilon(AdaptiveGoalEpsilon(n_goals=2, window=10),
                            LinearSchedule(1.0, 0.1, steps=100))
    for _ in range(10):
        eps.record(0, True)  # goal 0 succeeds: the authors' rule gives 0.1 at once
    assert eps.value(0, 0) == pytest.approx(0.1)
    assert eps.value(1, 0) == 1.0  # never reached and early: explores fully
    assert eps.value(1, 50) == pytest.approx(0.55)  # never reached, but the schedule caps it
    assert eps.value(1, 500) == pytest.approx(0.1)


def test_the_schedules_read_the_step_they_are_given_so_a_resumed_run_does_not_explore_afresh():
    """An actor of a run resumed at 10,000 env steps goes on with the run's schedules: its own
    count starts at 0, and a loop on that count would explore as at the run's start."""
    seen = {"epsilon2": [], "epsilon1": []}

    class Recording(CappedGoalEpsilon):
        def value(self, goal, step):
            seen["epsilon1"].append(step)
            return super().value(goal, step)

    def loop(schedule_step):
        return HierarchicalLoop(
            [Corridor()], [PositionCritic()], AlwaysRight(), 3, 2,
            epsilon2=lambda step: seen["epsilon2"].append(step) or 0.0,
            epsilon1=Recording(AdaptiveGoalEpsilon(3, 10), LinearSchedule(1.0, 0.1, 100)),
            sink=Recorder(), rng=np.random.default_rng(0), schedule_step=schedule_step)

    resumed = loop(lambda: 10_000)
    resumed.run(max_episodes=1)
    assert set(seen["epsilon2"]) == set(seen["epsilon1"]) == {10_000}
    assert resumed.epsilon1.value(1, resumed.schedule_step()) == pytest.approx(0.1)
    seen["epsilon2"].clear()
    seen["epsilon1"].clear()
    alone = loop(None)  # the tabular experiment: the loop's own count
    alone.run(max_episodes=1)
    assert seen["epsilon1"] == list(range(alone.total_steps))
