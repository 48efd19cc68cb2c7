"""Why a MiniGrid policy that solves its task with exploration fails greedily: it plays the
newest checkpoint at each epsilon, and at epsilon 0 finds where each failed episode entered a
cycle.

MiniGrid is deterministic and a greedy policy is a function of what it sees (one frame, and
for h-DQN the goal it pursues), so once the whole state (the agent's cell and way, what it
carries, every object of the grid, the goal) comes round again, the episode repeats that
stretch until the step limit: it can never succeed. A failed greedy episode is either caught
in such a cycle (how long, from which step) or wandered without one; and what the failed
episodes did (the key picked up, the door opened). For h-DQN, which level repeats itself: the
meta-controller choosing a goal again straight after that goal's option ran out of time (its
step limit, the goal unreached) is caught at its level too, whatever the controller did.

Run: .venv/bin/python -m bench.greedy_cycles RUN_DIR [--episodes 100] [--epsilons 0 0.05 0.1]
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hdqn.actors.evaluate import EvalRecorder, load_agent, play
from hdqn.common.agents import agent_named
from hdqn.common.algo.loop import ControllerTransition, EpisodeSummary, MetaTransition
from hdqn.common.domains import Domain
from hdqn.common.model.networks import prepare_torch

SEED = 20_000  # the first layout: apart from the bench's greedy evaluation (10,000 + seed)


@dataclass(frozen=True)
class Cycle:
    start: int  # the step at which the state first seen again was first seen
    length: int
    goal: int  # the goal the controller pursues in it (flat DQN: its one)


class CycleWatch(EvalRecorder):
    """The evaluation's sink, also keeping each step's whole state to find the first repeat."""

    def __init__(self, domain: Domain, flat: bool) -> None:
        super().__init__(domain, flat, None, None)
        self.seen: dict[int, dict[bytes, int]] = {}
        self.found: dict[int, Cycle] = {}
        self.cycles: list[Cycle | None] = []  # per episode, in the order they ended
        self._ended: dict[int, bool] = {}  # per env: its last step reached the goal or ended
        self._options: dict[int, list[tuple[int, bool]]] = {}  # (goal, ran out of time)
        self.options: list[list[tuple[int, bool]]] = []  # per episode, as `cycles`

    def controller_transition(self, transition: ControllerTransition) -> None:
        super().controller_transition(transition)
        index = transition.env_index
        self._ended[index] = (transition.goal_reached or transition.terminal
                              or transition.truncated)
        if index in self.found:
            return
        task = self.envs[index].unwrapped.task
        carried = task.carrying
        state = b"|".join((np.asarray(task.agent_pos, np.int64).tobytes(),
                           bytes([task.agent_dir, transition.goal]),
                           b"-" if carried is None else f"{carried.type}:{carried.color}".encode(),
                           task.grid.encode().tobytes()))
        seen = self.seen.setdefault(index, {})
        if state in seen:
            self.found[index] = Cycle(seen[state], transition.step - seen[state],
                                      transition.goal)
        else:
            seen[state] = transition.step

    def meta_transition(self, transition: MetaTransition) -> None:
        self._options.setdefault(transition.env_index, []).append(
            (transition.goal, not self._ended.get(transition.env_index, False)))

    def episode_end(self, summary: EpisodeSummary) -> None:
        super().episode_end(summary)
        self.cycles.append(self.found.pop(summary.env_index, None))
        self.seen.pop(summary.env_index, None)
        self.options.append(self._options.pop(summary.env_index, []))


def chosen_again(options: list[tuple[int, bool]]) -> int:
    """How often an option ran out of time and the next one pursued the same goal."""
    return sum(ran_out and goal == next_goal
               for (goal, ran_out), (next_goal, _) in itertools.pairwise(options))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", help="a MiniGrid run directory (or checkpoint)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0.0, 0.05, 0.1])
    parser.add_argument("--json", help="write the figures here too")
    args = parser.parse_args()
    agent = load_agent(args.run_dir)
    prepare_torch(1)
    solved_by = agent.domain.solved_by
    flat = not agent_named(agent.config.run.agent).hierarchical
    out: dict = {"run": args.run_dir, "env_steps": agent.counters.get("env_steps", 0)}
    played: dict[float, tuple[list[EpisodeSummary], CycleWatch]] = {}
    for epsilon in dict.fromkeys([*args.epsilons, 0.0]):  # the greedy episodes played once
        recorder = CycleWatch(agent.domain, flat)
        summaries = play(agent, args.episodes, epsilon=epsilon, seed=SEED, recorder=recorder)
        played[epsilon] = summaries, recorder
        if epsilon in args.epsilons:
            solved = np.mean([s.events.get(solved_by, 0) > 0 for s in summaries])
            out[f"success_at_{epsilon}"] = float(solved)
            print(f"epsilon {epsilon}: success {solved:.2f} over {len(summaries)} episodes")
    summaries, recorder = played[0.0]
    failed = [(s, c, o) for s, c, o in zip(summaries, recorder.cycles, recorder.options,
                                            strict=True) if not s.events.get(solved_by, 0)]
    caught = [c for _, c, _ in failed if c is not None]
    out |= {"greedy_failed": len(failed), "greedy_failed_in_a_cycle": len(caught),
            "cycle_lengths": [c.length for c in caught],
            "cycle_starts": [c.start for c in caught],
            "cycle_goals": {},
            "done_by_failed_episodes": {event: sum(s.events.get(event, 0) > 0
                                                   for s, _, _ in failed)
                                        for event in agent.domain.events}}
    print(f"greedy: {len(failed)} of {len(summaries)} episodes failed, {len(caught)} of them "
          f"caught in a cycle", end="")
    if caught:
        lengths = np.array(out["cycle_lengths"])
        starts = np.array(out["cycle_starts"])
        if not flat:  # which option the controller is caught in, by the goal's type
            kinds = [agent.domain.family.goals[c.goal].type for c in caught]
            out["cycle_goals"] = {kind: kinds.count(kind) for kind in dict.fromkeys(kinds)}
        pursuing = "".join(f", {count} pursuing a {kind}"
                           for kind, count in out["cycle_goals"].items())
        print(f" (length median {np.median(lengths):.0f}, {np.mean(lengths <= 4):.0%} of 4 "
              f"steps or fewer; entered at step {np.median(starts):.0f} at the median"
              f"{pursuing})", end="")
    done = ", ".join(f"{event} {count}" for event, count in
                     out["done_by_failed_episodes"].items())
    print(f"; the failed episodes did: {done}")
    if not flat:
        ran_out = [sum(r for _, r in options) for _, _, options in failed]
        again = [chosen_again(options) for _, _, options in failed]
        out |= {"failed_options_out_of_time": ran_out, "failed_goal_chosen_again": again}
        print(f"the meta-controller, in failed episodes: {sum(ran_out)} options ran out of "
              f"time; in {sum(a > 0 for a in again)} episodes it chose a goal again straight "
              f"after that goal's option ran out of time ({sum(again)} times)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
