"""Every SayCan task has a goal check and a gold plan that satisfies it in the symbolic world."""

from __future__ import annotations

import json

import pytest

from ctm_mcp.evaluation.goals import GOAL_ADAPTER
from ctm_mcp.evaluation.plans import MOTION_TOOLS
from ctm_mcp.evaluation.saycan import FAMILY_NAMES
from ctm_mcp.evaluation.symbolic import SymbolicState, execute, run_plan, shortest_plan
from ctm_mcp.evaluation.tasks import (
    CAFFEINATED,
    CHIPS,
    FOOD,
    SODAS,
    START_SATISFIES,
    EvalTask,
    get_task,
    load_eval_tasks,
)
from ctm_mcp.robot.catalog import OBJECT_KINDS

TASKS = load_eval_tasks()


def test_there_are_101_tasks_with_goals_and_plans() -> None:
    assert [t.id for t in TASKS] == list(range(1, 102))
    assert {t.family for t in TASKS} == set(FAMILY_NAMES)
    assert all(t.goal is not None and t.gold_plan for t in TASKS)
    assert get_task(56).id == 56
    with pytest.raises(KeyError):
        get_task(102)


@pytest.mark.parametrize("task", TASKS, ids=lambda t: f"task{t.id}")
def test_gold_plan_satisfies_the_goal_and_the_start_does_not(task: EvalTask) -> None:
    start = SymbolicState.from_spec(task.spec)
    end, results = run_plan(start, task.gold_plan)
    failures = [(c.as_text(), r) for c, r in zip(task.gold_plan, results, strict=True) if not r.ok]
    assert not failures
    assert task.goal.holds(end.view()), task.goal.describe()
    assert task.goal.holds(start.view()) == (task.id in START_SATISFIES)


@pytest.mark.parametrize("task", TASKS, ids=lambda t: f"task{t.id}")
def test_gold_plan_is_a_shortest_plan(task: EvalTask) -> None:
    best = shortest_plan(SymbolicState.from_spec(task.spec), task.goal)
    assert best is not None and len(best) == len(task.gold_plan) == task.gold_length


def test_no_task_is_satisfied_at_the_start() -> None:
    assert frozenset() == START_SATISFIES


def test_two_hand_plans_name_every_hand() -> None:
    for task in TASKS:
        state, both_full = SymbolicState.from_spec(task.spec), False
        for call in task.gold_plan:
            state, _ = execute(state, call)
            both_full |= all(state.in_hand(h) is not None for h in ("right", "left"))
        if both_full:
            assert all("hand" in c.arguments for c in task.gold_plan if c.tool in ("grasp", "place")), task.id


def test_gold_plans_use_instance_names_of_the_scene() -> None:
    for task in TASKS:
        names = set(task.spec.names)
        assert {c.arguments["object"] for c in task.gold_plan if c.tool == "grasp"} <= names, task.id
        assert all(c.tool in MOTION_TOOLS for c in task.gold_plan)


def test_goals_and_plans_are_json_data() -> None:
    for task in TASKS:
        assert GOAL_ADAPTER.validate_json(task.goal.model_dump_json()) == task.goal
        plan = json.loads(json.dumps([c.model_dump() for c in task.gold_plan]))
        assert all(set(step) == {"tool", "arguments"} for step in plan)


def test_kind_sets_are_catalog_kinds() -> None:
    for kinds in (CAFFEINATED, CHIPS, FOOD, SODAS):
        assert set(kinds) <= set(OBJECT_KINDS)
    assert "redbull" in CAFFEINATED and "7up" not in CAFFEINATED
    assert "apple" in FOOD and "water bottle" not in FOOD


def test_instructions_with_several_answers_accept_each() -> None:
    def accepts(task_id: int, obj: str, location: str) -> bool:
        task = get_task(task_id)
        state = SymbolicState.from_spec(task.spec)
        for call in (f"move_to {state.object(obj).location}", f"grasp {obj}", f"move_to {location}",
                     f"place {location}"):
            from ctm_mcp.evaluation.plans import parse_plan
            state, result = execute(state, parse_plan(call)[0])
            assert result.ok
        return task.goal.holds(state.view())

    assert accepts(41, "water_bottle", "user") and accepts(41, "tea", "user") and not accepts(41, "pepsi", "user")
    assert accepts(63, "energy_bar", "user") and accepts(63, "apple", "user")
    assert accepts(63, "multigrain_chips", "user")
    assert accepts(65, "pepsi", "far counter") and accepts(65, "redbull", "far counter")
    assert not accepts(65, "grapefruit_soda", "far counter")
    assert accepts(66, "redbull", "close counter") and not accepts(66, "grapefruit_soda", "close counter")
    assert accepts(68, "tea", "user") and accepts(68, "water_bottle", "user") and not accepts(68, "apple", "user")
    assert accepts(74, "multigrain_chips", "user") and not accepts(74, "tea", "user")
    assert accepts(75, "apple", "user") and not accepts(75, "7up", "user")
    assert not accepts(71, "apple", "user")


def test_judgements_are_recorded_where_the_reading_is_ours() -> None:
    by_id = {t.id: t for t in TASKS}
    for task_id in (1, 28, 39, 45, 56, 83, 85, 86, 91):
        assert by_id[task_id].judgement, task_id
    assert "scene:" in by_id[56].judgement
