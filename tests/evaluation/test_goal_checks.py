"""The goal predicate language."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from ctm_mcp.evaluation.goals import (
    GOAL_ADAPTER,
    WorldView,
    all_of,
    any_of,
    at,
    goal_satisfied,
    held,
    held_by_none,
    none_at,
    robot_at,
    uses_visited,
    visited,
)


def scene(*objects: tuple[str, str, str | None, str | None], robot: dict | None = None) -> dict:
    return {"robot": robot if robot is not None else {"x": 0.0, "y": 0.0, "yaw": 0.0},
            "locations": [],
            "objects": [{"name": n, "kind": k, "position": [0, 0, 0], "location": loc, "held_by": hand}
                        for n, k, loc, hand in objects]}


WORLD = scene(("coke", "coke", "user", None), ("coke_2", "coke", "table", None), ("pepsi", "pepsi", None, "right"),
              ("apple", "apple", "trash can", None))


def test_at_counts_resting_objects_of_the_kinds() -> None:
    assert goal_satisfied(at("coke", "user"), WORLD)
    assert not goal_satisfied(at("coke", "user", count=2), WORLD)
    assert goal_satisfied(at("coke", ("user", "table"), count=2), WORLD)
    assert not goal_satisfied(at("pepsi", "user"), WORLD)                       # held, not resting
    assert goal_satisfied(at(("coke", "apple"), ("user", "trash can"), count=2, distinct_kinds=True), WORLD)
    assert not goal_satisfied(at("coke", ("user", "table"), count=2, distinct_kinds=True), WORLD)


def test_none_at() -> None:
    assert goal_satisfied(none_at("far counter"), WORLD)
    assert not goal_satisfied(none_at("table"), WORLD)
    assert goal_satisfied(none_at("table", kinds="pepsi"), WORLD)
    assert not goal_satisfied(none_at("trash can", kinds=("apple", "sponge")), WORLD)


def test_held_and_held_by_none() -> None:
    assert goal_satisfied(held("pepsi"), WORLD)
    assert goal_satisfied(held("pepsi", hand="right"), WORLD)
    assert not goal_satisfied(held("pepsi", hand="left"), WORLD)
    assert not goal_satisfied(held("coke"), WORLD)
    assert not goal_satisfied(held_by_none(), WORLD)
    assert goal_satisfied(held_by_none("coke"), WORLD)


def test_visited_and_robot_at() -> None:
    assert goal_satisfied(visited("table", "user"), WORLD, visited=["user", "table", "far counter"])
    assert not goal_satisfied(visited("table", "trash can"), WORLD, visited=["user", "table"])
    # robot_at reads the robot's location when the state has one, else the last visited location
    assert goal_satisfied(robot_at("table"), WORLD, visited=["user", "table"])
    assert not goal_satisfied(robot_at("table"), WORLD, visited=["table", "user"])
    assert not goal_satisfied(robot_at("table"), WORLD)
    with_location = scene(robot={"x": 0, "y": 0, "yaw": 0, "location": None})
    assert not goal_satisfied(robot_at("table"), with_location, visited=["table"])


def test_connectives() -> None:
    assert goal_satisfied(all_of(at("coke", "user"), held("pepsi")), WORLD)
    assert not goal_satisfied(all_of(at("coke", "user"), held("apple")), WORLD)
    assert goal_satisfied(any_of(held("apple"), at("apple", "trash can")), WORLD)
    assert not goal_satisfied(any_of(held("apple"), at("apple", "user")), WORLD)


def test_goals_are_json_data() -> None:
    goal = all_of(at(("coke", "pepsi"), "user", count=2, distinct_kinds=True),
                  any_of(none_at("table"), visited("table", "far counter")), robot_at("table"), held_by_none())
    data = goal.model_dump(mode="json")
    assert data["op"] == "all_of" and data["goals"][0]["kinds"] == ["coke", "pepsi"]
    assert GOAL_ADAPTER.validate_python(data) == goal
    assert GOAL_ADAPTER.validate_json(goal.model_dump_json()) == goal


def test_describe_reads_like_the_constructor() -> None:
    goal = all_of(at("coke", "user"), at(("pepsi", "coke"), "user", count=2, distinct_kinds=True),
                  none_at("trash can", kinds="7up"), visited("table"), robot_at("table"), held("coke", hand="left"))
    assert goal.describe() == ("all_of(at(coke, user), at({coke, pepsi}, user, count=2, distinct kinds), "
                               "none_at(trash can, kinds=7up), visited(table), robot_at(table), "
                               "held(coke, hand=left))")


def test_typos_fail_when_the_goal_is_built() -> None:
    with pytest.raises(ValidationError, match="cok"):
        at("cok", "user")
    with pytest.raises(ValidationError, match="tabel"):
        none_at("tabel")
    with pytest.raises(ValidationError):
        robot_at("moon")
    with pytest.raises(ValidationError):
        at("coke", "user", count=0)
    with pytest.raises(ValidationError):
        all_of()


def test_uses_visited() -> None:
    assert uses_visited(any_of(at("coke", "user"), all_of(visited("table"))))
    assert uses_visited(robot_at("table"))
    assert not uses_visited(all_of(at("coke", "user"), held("coke")))


def test_world_view_tolerates_missing_fields() -> None:
    view = WorldView.from_scene({"objects": [{"name": "coke", "kind": "coke"}]})
    assert view.objects[0].location is None and view.objects[0].held_by is None and view.robot_location is None
