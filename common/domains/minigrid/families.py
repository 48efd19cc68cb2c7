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

Which task ids belong to which family is `MINIGRID_FAMILIES` of the config (checked there,
before any process starts); this module adds what each family holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from minigrid.core.actions import Actions
from minigrid.core.constants import COLOR_NAMES

CARRIABLE = ("key", "ball", "box")
DOOR_STATES = ("locked", "closed", "open")
EVERY_COLOUR = tuple(COLOR_NAMES)
MOVES = (Actions.left, Actions.right, Actions.forward)


@dataclass(frozen=True)
class Kind:
    """A goal: objects of one type and colour, reached when carried (key, ball, box), when
    open (door) or when stood on (the goal square)."""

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

    @cached_property
    def goals(self) -> tuple[Kind, ...]:
        return tuple(Kind(kind, colour, kind if len(colours) == 1 else f"{colour}_{kind}")
                     for kind, colours in self.objects for colour in colours)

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
        """The planes of a goal's objects: its mask is where any of them is 1."""
        return tuple(self.plane[name] for name in _object_planes(self.goals[goal]))

    @property
    def events(self) -> tuple[str, ...]:
        """One per object type, in goal order: a key, ball or box picked up, a door opened,
        the goal square reached."""
        return tuple(kind for kind, _ in self.objects)


def _object_planes(goal: Kind) -> tuple[str, ...]:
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
