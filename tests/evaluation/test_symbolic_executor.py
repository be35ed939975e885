"""The symbolic executor and the shortest-plan search."""

from __future__ import annotations

import pytest

from ctm_mcp.evaluation.goals import all_of, at, held, robot_at, visited
from ctm_mcp.evaluation.plans import PlanSyntaxError, ToolCall, format_plan, parse_plan
from ctm_mcp.evaluation.symbolic import SymbolicState, distance_to_goal, execute, run_plan, shortest_plan
from ctm_mcp.robot.scene_spec import parse_scene_spec


def start(text: str) -> SymbolicState:
    return SymbolicState.from_spec(parse_scene_spec(text))


def test_plan_text_round_trips() -> None:
    plan = parse_plan("move_to trash can; grasp coke_2 hand=left; place close counter hand=right; place user; "
                      "query_scene; stop")
    assert plan[0] == ToolCall(tool="move_to", arguments={"target": "trash can"})
    assert plan[1].arguments == {"object": "coke_2", "hand": "left"}
    assert plan[2].arguments == {"location": "close counter", "hand": "right"}
    assert plan[4] == ToolCall(tool="query_scene")
    assert parse_plan(format_plan(plan)) == plan
    assert plan[0].model_dump() == {"tool": "move_to", "arguments": {"target": "trash can"}}
    for bad in ("fly table", "grasp", "grasp a b", "place", "move_to", "stop now"):
        with pytest.raises(PlanSyntaxError):
            parse_plan(bad)


def test_fetch_and_deliver() -> None:
    s0 = start("coke on table")
    s1, results = run_plan(s0, parse_plan("move_to table; grasp coke; move_to user; place user"))
    assert all(r.ok for r in results)
    coke = s1.object("coke")
    assert coke is not None and coke.location == "user" and coke.held_by is None
    assert s1.visited == ("user", "table", "user")
    assert at("coke", "user").holds(s1.view())


def test_preconditions_fail_and_change_nothing() -> None:
    s0 = start("coke on table, pepsi on table, 7up on table, apple on far counter at back")
    s, r = execute(s0, ToolCall(tool="grasp", arguments={"object": "coke"}))
    assert (r.ok, r.error_kind, r.reason) == (False, "failed", "not_at_location") and s == s0
    s, _ = execute(s0, ToolCall(tool="move_to", arguments={"target": "table"}))
    s, r = execute(s, ToolCall(tool="place", arguments={"location": "table"}))
    assert r.reason == "hand_empty"
    s, _ = execute(s, ToolCall(tool="grasp", arguments={"object": "coke"}))
    assert s.in_hand("right").name == "coke"
    s, r = execute(s, ToolCall(tool="grasp", arguments={"object": "coke"}))
    assert r.reason == "already_held"
    s, r = execute(s, ToolCall(tool="grasp", arguments={"object": "pepsi", "hand": "right"}))
    assert r.reason == "hand_full"
    s, _ = execute(s, ToolCall(tool="grasp", arguments={"object": "pepsi"}))
    assert s.in_hand("left").name == "pepsi"
    s, r = execute(s, ToolCall(tool="grasp", arguments={"object": "7up"}))
    assert r.reason == "hand_full"
    s, r = execute(s, ToolCall(tool="place", arguments={"location": "user"}))
    assert r.reason == "not_at_location"
    s, r = execute(s, ToolCall(tool="place", arguments={"location": "table"}))   # auto: the right hand first
    assert r.ok and s.object("coke").location == "table" and s.in_hand("left").name == "pepsi"
    s, r = execute(s, ToolCall(tool="place", arguments={"location": "table", "hand": "right"}))
    assert r.reason == "hand_empty"
    s, _ = execute(s, ToolCall(tool="move_to", arguments={"target": "far counter"}))
    s, r = execute(s, ToolCall(tool="grasp", arguments={"object": "apple"}))
    assert r.reason == "unreachable"


def test_invalid_calls() -> None:
    s0 = start("coke on table")
    for call, reason in [
        (ToolCall(tool="fly"), "unknown_tool"),
        (ToolCall(tool="reset_scene"), "not_modelled"),
        (ToolCall(tool="move_to", arguments={"target": "moon"}), "unknown_target"),
        (ToolCall(tool="move_to"), "invalid_arguments"),
        (ToolCall(tool="grasp", arguments={"object": "banana"}), "unknown_target"),
        (ToolCall(tool="grasp", arguments={"object": "coke", "hand": "third"}), "invalid_arguments"),
        (ToolCall(tool="place", arguments={"location": "roof"}), "unknown_target"),
    ]:
        s, r = execute(s0, call)
        assert (r.error_kind, r.reason) == ("invalid", reason) and s == s0


def test_kinds_aliases_and_dict_calls() -> None:
    s0 = start("robot at table, two cokes on table at back, coke on table")
    s, r = execute(s0, {"tool": "grasp", "arguments": {"object": "coke can"}})
    assert r.ok and s.in_hand("right").name == "coke_3"            # the reachable one
    s, r = execute(s, {"tool": "move_to", "arguments": {"target": "the trash"}})
    assert r.ok and s.robot_at == "trash can"
    s, r = execute(s, {"tool": "move_to", "arguments": {"x": 1.0, "y": 2.0, "yaw": 0.0}})
    assert r.ok and s.robot_at is None and s.visited[-1] == "trash can"


def test_read_only_tools_and_estop() -> None:
    s0 = start("robot at table, coke on table")
    for tool in ("query_scene", "look", "get_robot_state"):
        assert execute(s0, ToolCall(tool=tool)) == (s0, execute(s0, ToolCall(tool=tool))[1])
    s, _ = execute(s0, ToolCall(tool="stop"))
    s, r = execute(s, ToolCall(tool="grasp", arguments={"object": "coke"}))
    assert r.reason == "estop_latched"
    s, _ = execute(s, ToolCall(tool="resume"))
    assert execute(s, ToolCall(tool="grasp", arguments={"object": "coke"}))[1].ok


def test_query_scene_shape() -> None:
    s = start("robot at table, coke on table, sponge in left hand")
    q = s.query_scene()
    assert q["robot"]["location"] == "table" and q["robot"]["hands"] == {"right": None, "left": "sponge"}
    assert {o["name"]: (o["location"], o["held_by"]) for o in q["objects"]} == {
        "coke": ("table", None), "sponge": (None, "left")}
    assert {loc["name"] for loc in q["locations"]} == {"table", "close counter", "far counter", "trash can", "user"}


def test_shortest_plan() -> None:
    s0 = start("coke on table, pepsi on table")
    plan = shortest_plan(s0, at(("coke", "pepsi"), "user", count=2))
    assert plan is not None and len(plan) == 6                       # both hands, one trip
    assert at(("coke", "pepsi"), "user", count=2).holds(run_plan(s0, plan)[0].view())
    assert shortest_plan(s0, at("coke", "table")) == ()
    assert distance_to_goal(s0, held("coke")) == 2
    assert distance_to_goal(start("nav only"), visited("table", "far counter")) == 2
    assert distance_to_goal(start("nav only"), robot_at("user")) == 0
    assert distance_to_goal(start("coke on table at back"), held("coke"), max_depth=6) is None
    stopped = execute(s0, ToolCall(tool="stop"))[0]
    plan = shortest_plan(stopped, held("coke"))
    assert plan is not None and plan[0].tool == "resume" and len(plan) == 3
    assert shortest_plan(stopped, all_of(at("coke", "table"))) == ()
