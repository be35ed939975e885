"""Goal checks over a final world state, written as data.

A goal is a small tree of pydantic models (JSON-serialisable; ``op`` tells them apart) evaluated over a
:class:`WorldView`: the objects of a ``query_scene`` result plus the list of locations the robot's base stood at
during the episode. The leaves:

``at(kinds, locations, count=1, distinct_kinds=False)``
    At least ``count`` objects whose kind is in ``kinds`` rest (not held) at one of ``locations``; with
    ``distinct_kinds`` they must be of ``count`` different kinds.
``none_at(locations, kinds=None)``
    No object (of ``kinds``, when given) rests at any of ``locations``.
``held(kinds, hand=None, count=1)``
    At least ``count`` objects of ``kinds`` are held (by ``hand``, when given).
``held_by_none(kinds=None)``
    No object (of ``kinds``, when given) is held.
``visited(locations)``
    The robot's base stood at every one of ``locations`` at some time in the episode.
``robot_at(location)``
    The robot ends at ``location``: ``state["robot"]["location"]`` when the state carries it, else the last
    entry of the visited list.

and the connectives ``all_of(goals)``, ``any_of(goals)``. Kinds and locations are checked against the catalog
when a goal is built, so a typo in a task table fails at import, not at scoring time.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter

from ctm_mcp.robot.catalog import LOCATIONS, OBJECT_KINDS
from ctm_mcp.schemas.vocabulary import HeldBy


@dataclass(frozen=True)
class ObjectView:
    """What a goal check reads of one object."""

    name: str
    kind: str
    location: str | None
    held_by: str | None


@dataclass(frozen=True)
class WorldView:
    """What a goal check reads of a world: its objects, where the robot is, where its base has stood."""

    objects: tuple[ObjectView, ...]
    robot_location: str | None
    visited: tuple[str, ...] = ()

    @classmethod
    def from_scene(cls, scene: Mapping[str, Any], visited: Sequence[str] = ()) -> WorldView:
        """From a ``query_scene`` structured result and the episode's visited locations (oldest first)."""
        objects = tuple(ObjectView(str(o["name"]), str(o["kind"]), o.get("location"), o.get("held_by"))
                        for o in scene.get("objects", ()))
        robot = scene.get("robot") or {}
        location = robot.get("location") if "location" in robot else (visited[-1] if visited else None)
        return cls(objects, location, tuple(visited))


def _names(values: str | Iterable[str]) -> tuple[str, ...]:
    return (values,) if isinstance(values, str) else tuple(sorted(set(values)))


def _show(values: tuple[str, ...]) -> str:
    return values[0] if len(values) == 1 else "{" + ", ".join(values) + "}"


class _Goal(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def holds(self, world: WorldView) -> bool:  # pragma: no cover - every leaf overrides it
        raise NotImplementedError

    def describe(self) -> str:  # pragma: no cover
        raise NotImplementedError


def _check_kinds(values: tuple[str, ...]) -> tuple[str, ...]:
    unknown = [v for v in values if v not in OBJECT_KINDS]
    if unknown or not values:
        raise ValueError(f"unknown object kinds {unknown} (known: {list(OBJECT_KINDS)})")
    return tuple(sorted(set(values)))


def _check_locations(values: tuple[str, ...]) -> tuple[str, ...]:
    unknown = [v for v in values if v not in LOCATIONS]
    if unknown or not values:
        raise ValueError(f"unknown locations {unknown} (known: {list(LOCATIONS)})")
    return tuple(sorted(set(values)))


def _check_location(value: str) -> str:
    return _check_locations((value,))[0]


Kinds = Annotated[tuple[str, ...], AfterValidator(_check_kinds)]
Locations = Annotated[tuple[str, ...], AfterValidator(_check_locations)]
LocationName = Annotated[str, AfterValidator(_check_location)]


class At(_Goal):
    """At least ``count`` objects of ``kinds`` rest (not held) at one of ``locations``."""

    op: Literal["at"] = "at"
    kinds: Kinds
    locations: Locations
    count: int = Field(1, ge=1)
    distinct_kinds: bool = False


    def holds(self, world: WorldView) -> bool:
        found = [o for o in world.objects
                 if o.kind in self.kinds and o.held_by is None and o.location in self.locations]
        n = len({o.kind for o in found}) if self.distinct_kinds else len(found)
        return n >= self.count

    def describe(self) -> str:
        extra = f", count={self.count}" if self.count != 1 else ""
        extra += ", distinct kinds" if self.distinct_kinds else ""
        return f"at({_show(self.kinds)}, {_show(self.locations)}{extra})"


class NoneAt(_Goal):
    """No object (of ``kinds``, when given) rests at any of ``locations``."""

    op: Literal["none_at"] = "none_at"
    locations: Locations
    kinds: Kinds | None = None


    def holds(self, world: WorldView) -> bool:
        return not any(o.held_by is None and o.location in self.locations
                       and (self.kinds is None or o.kind in self.kinds) for o in world.objects)

    def describe(self) -> str:
        what = "" if self.kinds is None else f", kinds={_show(self.kinds)}"
        return f"none_at({_show(self.locations)}{what})"


class Held(_Goal):
    """At least ``count`` objects of ``kinds`` are held (by ``hand``, when given)."""

    op: Literal["held"] = "held"
    kinds: Kinds
    hand: HeldBy | None = None
    count: int = Field(1, ge=1)


    def holds(self, world: WorldView) -> bool:
        n = sum(1 for o in world.objects if o.kind in self.kinds and o.held_by is not None
                and (self.hand is None or o.held_by == self.hand))
        return n >= self.count

    def describe(self) -> str:
        extra = (f", hand={self.hand}" if self.hand else "") + (f", count={self.count}" if self.count != 1 else "")
        return f"held({_show(self.kinds)}{extra})"


class HeldByNone(_Goal):
    """No object (of ``kinds``, when given) is held."""

    op: Literal["held_by_none"] = "held_by_none"
    kinds: Kinds | None = None


    def holds(self, world: WorldView) -> bool:
        return not any(o.held_by is not None and (self.kinds is None or o.kind in self.kinds) for o in world.objects)

    def describe(self) -> str:
        return "held_by_none()" if self.kinds is None else f"held_by_none({_show(self.kinds)})"


class Visited(_Goal):
    """The robot's base stood at every one of ``locations`` during the episode (any order)."""

    op: Literal["visited"] = "visited"
    locations: Locations


    def holds(self, world: WorldView) -> bool:
        return set(self.locations) <= set(world.visited)

    def describe(self) -> str:
        return f"visited({_show(self.locations)})"


class RobotAt(_Goal):
    """The robot ends the episode standing at ``location``."""

    op: Literal["robot_at"] = "robot_at"
    location: LocationName

    def holds(self, world: WorldView) -> bool:
        return world.robot_location == self.location

    def describe(self) -> str:
        return f"robot_at({self.location})"


class AllOf(_Goal):
    """Every one of ``goals`` holds."""

    op: Literal["all_of"] = "all_of"
    goals: tuple[Goal, ...] = Field(min_length=1)

    def holds(self, world: WorldView) -> bool:
        return all(g.holds(world) for g in self.goals)

    def describe(self) -> str:
        return "all_of(" + ", ".join(g.describe() for g in self.goals) + ")"


class AnyOf(_Goal):
    """At least one of ``goals`` holds."""

    op: Literal["any_of"] = "any_of"
    goals: tuple[Goal, ...] = Field(min_length=1)

    def holds(self, world: WorldView) -> bool:
        return any(g.holds(world) for g in self.goals)

    def describe(self) -> str:
        return "any_of(" + ", ".join(g.describe() for g in self.goals) + ")"


Goal = Annotated[At | NoneAt | Held | HeldByNone | Visited | RobotAt | AllOf | AnyOf, Field(discriminator="op")]
AllOf.model_rebuild()
AnyOf.model_rebuild()

#: Validates a goal from its JSON form: ``GOAL_ADAPTER.validate_python({"op": "at", ...})``.
GOAL_ADAPTER: TypeAdapter[Goal] = TypeAdapter(Goal)


def uses_visited(goal: Goal) -> bool:
    """Whether a goal reads the visited list (so a search must tell states apart by it)."""
    if isinstance(goal, (AllOf, AnyOf)):
        return any(uses_visited(g) for g in goal.goals)
    return isinstance(goal, (Visited, RobotAt))


def goal_satisfied(goal: Goal, scene: Mapping[str, Any], visited: Sequence[str] = ()) -> bool:
    """Whether ``goal`` holds for a ``query_scene`` result and the episode's visited locations."""
    return goal.holds(WorldView.from_scene(scene, visited))


# Constructors, so task tables read like the predicates they are.

def at(kinds: str | Iterable[str], location: str | Iterable[str], count: int = 1,
       distinct_kinds: bool = False) -> At:
    """``at("coke", "user")``, ``at(SODAS, "user", count=2, distinct_kinds=True)``."""
    return At(kinds=_names(kinds), locations=_names(location), count=count, distinct_kinds=distinct_kinds)


def none_at(location: str | Iterable[str], kinds: str | Iterable[str] | None = None) -> NoneAt:
    """``none_at("table")``; ``none_at("trash can", kinds="sponge")``."""
    return NoneAt(locations=_names(location), kinds=None if kinds is None else _names(kinds))


def held(kinds: str | Iterable[str], hand: HeldBy | None = None, count: int = 1) -> Held:
    """``held("coke")``."""
    return Held(kinds=_names(kinds), hand=hand, count=count)


def held_by_none(kinds: str | Iterable[str] | None = None) -> HeldByNone:
    """``held_by_none()``: both hands empty."""
    return HeldByNone(kinds=None if kinds is None else _names(kinds))


def visited(*locations: str) -> Visited:
    """``visited("close counter", "far counter", "table")``."""
    return Visited(locations=_names(locations))


def robot_at(location: str) -> RobotAt:
    """``robot_at("table")``."""
    return RobotAt(location=location)


def all_of(*goals: Goal) -> AllOf:
    """Every goal holds."""
    return AllOf(goals=goals)


def any_of(*goals: Goal) -> AnyOf:
    """Some goal holds."""
    return AnyOf(goals=goals)
