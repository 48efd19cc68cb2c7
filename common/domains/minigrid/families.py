"""The MiniGrid task families h-DQN plays, and the goals and planes each one's layouts call for.

A family lists the object types its layouts hold, each with the colours minigrid's generator
may give it (read from minigrid's envs/: DoorKey's key and door are always yellow, the
RoomGrid tasks draw every colour at random, a goal square is green). Its vocabulary is one
goal per (type, colour), named "red_key" where the family colours that type and plain "key"
where it has one colour only, so DoorKey keeps its goals key, door and goal. The planes follow
the vocabulary: walls; per goal its object's plane (a door's three, by state: locked, closed,
open); the agent on one of four planes by the way it faces; a plane of ones per kind of
object that can be carried, while it is. A family also names the actions its task needs and
the event that solves it (the one that pays the reward).

A family whose task needs the drop action may also have the goal "drop" (`minigrid.drop_goal`):
reached when what is carried is put down, there to be chosen while something is. Where the prize
can only be taken with empty hands (KeyCorridor's ball after its key), this makes the step the
controller must otherwise find inside the prize's option a subgoal of its own. Its mask is the
carried-object planes: everywhere while carrying, nowhere after.

Which task ids belong to which family is `MINIGRID_FAMILIES` of the config (checked there,
before any process starts); this module adds what each family holds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

from minigrid.core.actions import Actions
from minigrid.core.constants import COLOR_NAMES

CARRIABLE = ("key", "ball", "box")
DROP = "drop"
DOOR_STATES = ("locked", "closed", "open")
EVERY_COLOUR = tuple(COLOR_NAMES)
MOVES = (Actions.left, Actions.right, Actions.forward)


@dataclass(frozen=True)
class Kind:
    """A goal: objects of one type and colour, reached when carried (key, ball, box), when
    open (door) or when stood on (the goal square); or "drop", reached when hands empty."""

    type: str
    colour: str
    name: str

    @property
    def carriable(self) -> bool:
        return self.type in CARRIABLE


@dataclass(frozen=True)
class Family:
    name: str
    objects: tuple[tuple[str, tuple[str, ...]], ...]  # (type, its colours), in goal order
    actions: tuple[Actions, ...]
    solved_by: str  # the event (an object type) whose step pays the reward and ends the task
    drop_goal: bool = False

    @property
    def drops(self) -> bool:
        """Whether its task needs the drop action (and so may have the drop goal)."""
        return Actions.drop in self.actions

    def with_drop_goal(self) -> Family:
        if not self.drops:
            raise ValueError(f"the {self.name} family has no drop action, so no drop goal")
        return dataclasses.replace(self, drop_goal=True)

    @cached_property
    def goals(self) -> tuple[Kind, ...]:
        objects = tuple(Kind(kind, colour, kind if len(colours) == 1 else f"{colour}_{kind}")
                        for kind, colours in self.objects for colour in colours)
        return (*objects, Kind(DROP, "", DROP)) if self.drop_goal else objects

    @cached_property
    def planes(self) -> tuple[str, ...]:
        """Every plane's name, in the order of the observation's planes."""
        own = [name for goal in self.goals for name in _object_planes(goal)]
        carried = [f"carrying_{goal.name}" for goal in self.goals if goal.carriable]
        return ("wall", *own, "agent_right", "agent_down", "agent_left", "agent_up", *carried)

    @cached_property
    def plane(self) -> dict[str, int]:
        return {name: index for index, name in enumerate(self.planes)}

    def goal_planes(self, goal: int) -> tuple[int, ...]:
        """The planes of a goal's objects (the drop goal's: the carried objects'): its mask is
        where any of them is 1."""
        if self.goals[goal].type == DROP:
            return tuple(self.plane[f"carrying_{g.name}"] for g in self.goals if g.carriable)
        return tuple(self.plane[name] for name in _object_planes(self.goals[goal]))

    @property
    def events(self) -> tuple[str, ...]:
        """One per object type, in goal order: a key, ball or box picked up, a door opened,
        the goal square reached; and, with the drop goal, a carried object put down."""
        return (*(kind for kind, _ in self.objects), *((DROP,) if self.drop_goal else ()))


def _object_planes(goal: Kind) -> tuple[str, ...]:
    if goal.type == DROP:
        return ()
    if goal.type == "door":
        return tuple(f"{goal.name}_{state}" for state in DOOR_STATES)
    return (goal.name,)


PICK_AND_OPEN = (*MOVES, Actions.pickup, Actions.toggle)
WITH_DROP = (*PICK_AND_OPEN, Actions.drop)  # a carried key must go before the prize is taken
FAMILIES = {family.name: family for family in (
    Family("DoorKey", (("key", ("yellow",)), ("door", ("yellow",)), ("goal", ("green",))),
           PICK_AND_OPEN, "goal"),
    Family("Unlock", (("key", EVERY_COLOUR), ("door", EVERY_COLOUR)), PICK_AND_OPEN, "door"),
    Family("UnlockPickup", (("key", EVERY_COLOUR), ("door", EVERY_COLOUR),
                            ("box", EVERY_COLOUR)), WITH_DROP, "box"),
    Family("BlockedUnlockPickup", (("ball", EVERY_COLOUR), ("key", EVERY_COLOUR),
                                   ("door", EVERY_COLOUR), ("box", EVERY_COLOUR)),
           WITH_DROP, "box"),
    Family("KeyCorridor", (("key", EVERY_COLOUR), ("door", EVERY_COLOUR),
                           ("ball", EVERY_COLOUR)), WITH_DROP, "ball"),
    Family("MultiRoom", (("door", EVERY_COLOUR), ("goal", ("green",))),
           (*MOVES, Actions.toggle), "goal"),
)}
