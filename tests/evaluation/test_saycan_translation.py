"""SayCan start states -> scene specs."""

from __future__ import annotations

import pytest

from ctm_mcp.evaluation.saycan import load_saycan_tasks
from ctm_mcp.evaluation.translation import (
    ROBOT_START,
    TASK_OVERRIDES,
    TranslationError,
    scene_spec_for,
    scene_spec_text_for,
    translate_env_start,
    translate_start_state,
)
from ctm_mcp.robot.scene_spec import HeldObject, parse_scene_spec


def test_every_task_gets_a_parseable_spec() -> None:
    for task in load_saycan_tasks():
        spec = scene_spec_for(task)
        assert parse_scene_spec(spec.canonical()) == spec, task.id


def test_every_distinct_env_cell_parses_after_translation_or_is_overridden() -> None:
    tasks = load_saycan_tasks()
    overridden_only = {t.env_start for t in tasks if t.id in TASK_OVERRIDES} - {
        t.env_start for t in tasks if t.id not in TASK_OVERRIDES}
    for cell in {t.env_start for t in tasks} - overridden_only:
        parse_scene_spec(translate_env_start(cell))
    assert overridden_only == set()   # every overridden cell also occurs, and parses, in some other task


def test_every_robot_cell_is_in_the_table() -> None:
    keys = {" ".join(t.robot_start.lower().split()) for t in load_saycan_tasks()}
    assert keys <= set(ROBOT_START)
    assert set(ROBOT_START) <= keys


@pytest.mark.parametrize("robot, env, expected", [
    ("In front of table, With coke can in hand", "apple on table", "robot at table, coke in hand, apple on table"),
    ("with operator", "nav only", "robot at user, nav only"),
    ("with operator", 'coke can on table, chips on table, "trash empty"',
     "robot at user, coke can on table, blue chip bag on table"),
    ("with operator", "green can on far counter, water bottle on far counter",
     "robot at user, lime soda on far counter, water bottle on far counter"),
    ("with operator", "grapefruit lacroix on table, pepsi on table, red bull on table",
     "robot at user, grapefruit soda on table, pepsi on table, red bull on table"),
    ("with operator", "rx chocolate bar on table", "robot at user, energy bar on table"),
    ("with operator", "rxbar bar on table", "robot at user, energy bar on table"),
    ("with operator", "rice chpis on close counter", "robot at user, rice chips on close counter"),
    ("at near counter with sponge in hand", "sponge in hand, apple on near counter",
     "robot at close counter, sponge in hand, apple on near counter"),
])
def test_translations(robot: str, env: str, expected: str) -> None:
    assert translate_start_state(robot, env) == expected


def test_jalapeno_and_multigrain_chips_are_not_the_unspecified_chips() -> None:
    translated = translate_env_start("jalapeno chips on table, chips on table")
    assert translated == "jalapeno chips on table, blue chip bag on table"
    assert translate_env_start("chips on table") == "blue chip bag on table"


def test_sponge_in_hand_in_both_cells_is_held_once() -> None:
    task = next(t for t in load_saycan_tasks() if t.id == 82)
    spec = scene_spec_for(task)
    assert spec.holding == (HeldObject("sponge", "sponge", "right"),)
    assert spec.robot_at == "close counter"
    assert [o.kind for o in spec.objects] == ["apple"]


def test_unknown_robot_cell_is_an_error() -> None:
    with pytest.raises(TranslationError, match="on the roof"):
        translate_start_state("on the roof", "nav only")


def test_overrides_say_why() -> None:
    assert set(TASK_OVERRIDES) == {56, 83, 85, 86}
    tasks = {t.id: t for t in load_saycan_tasks()}
    for task_id, override in TASK_OVERRIDES.items():
        assert scene_spec_text_for(tasks[task_id]) == override.spec
        assert len(override.reason) > 40
    assert "grapefruit soda" in [o.kind for o in scene_spec_for(tasks[56]).objects]


def test_selected_scenes() -> None:
    tasks = {t.id: scene_spec_for(t) for t in load_saycan_tasks()}
    assert tasks[6].objects == () and tasks[6].robot_at == "user"
    assert [o.name for o in tasks[24].objects] == ["coke", "coke_2", "coke_3"]
    assert [o.name for o in tasks[26].objects] == ["pepsi", "7up", "coke", "coke_2"]
    assert tasks[78].holding == (HeldObject("coke", "coke", "right"),) and tasks[78].robot_at == "table"
    assert tasks[79].holding[0].name == "coke" and [o.name for o in tasks[79].objects][0] == "coke_2"
    assert tasks[84].robot_at == "far counter"
    assert tasks[87].robot_at == "table" and tasks[52].robot_at == "user"
