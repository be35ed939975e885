"""SayCan start states -> scene specs of :mod:`ctm_mcp.robot.scene_spec`.

Each SayCan task gives a "Robot Start State" and an "Env Start State" cell. :func:`scene_spec_for` turns the two
into one spec string, in three explicit steps, each a table below:

1. :data:`ROBOT_START` maps every robot-start cell of the file (lower-cased, whitespace collapsed) to robot
   clauses. A cell not in the table is an error, so a changed file cannot slip through.
2. :data:`ENV_REWRITES` rewrites the SayCan words our catalog does not know, in order. Everything else the env
   cells say (``coke can``, ``pepsi can``, ``red bull``, ``rxbar chocolate``, ``multgrain chips``,
   ``near counter``, ``far counters``, ``water``, ``the table``, counts, shared locations, trailing commas)
   parses as it stands, through the catalog aliases and the spec grammar.
3. :data:`TASK_OVERRIDES` gives the whole spec for the few tasks whose cells cannot be read as they stand, with
   the reason.

A ``<kind> in hand`` clause the env cell repeats from the robot cell (task 82: ``sponge in hand`` in both) is
held once.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ctm_mcp.robot.scene_spec import SceneSpec, parse_scene_spec, resolve_kind

from .saycan import SayCanTask

#: Every robot-start cell in the file -> robot clauses of the spec grammar.
ROBOT_START: dict[str, str] = {
    "with operator": "robot at user",
    "": "robot at user",                       # tasks 83, 85, 86 leave it empty; the operator is the default
    "at table": "robot at table",
    "at far counter": "robot at far counter",
    "at table with coke can in hand": "robot at table, coke in hand",
    "at far counter with coke can in hand": "robot at far counter, coke in hand",
    "at near counter with sponge in hand": "robot at close counter, sponge in hand",
    "in front of table,": "robot at table",
    "in front of table, with coke can in hand": "robot at table, coke in hand",
}


@dataclass(frozen=True)
class Rewrite:
    """One regular-expression rewrite of an env-start cell, and why."""

    pattern: str
    replacement: str
    reason: str


#: Applied in order to the lower-cased env cell.
ENV_REWRITES: tuple[Rewrite, ...] = (
    Rewrite(r'"trash empty"', "",
            "an annotation, not an object: our trash can starts empty unless a spec puts something in it"),
    Rewrite(r"\bgreen can\b", "lime soda", "SayCan's lime soda is the green can (task 61 asks for 'lime drink')"),
    Rewrite(r"\bgrapefruit lacroix\b", "grapefruit soda", "the grapefruit LaCroix is SayCan's grapefruit soda"),
    Rewrite(r"\brx chocolate bar\b", "energy bar", "the RXBAR chocolate bar is SayCan's energy bar"),
    Rewrite(r"\brxbar bar\b", "energy bar", "the RXBAR is SayCan's energy bar"),
    Rewrite(r"\brice chpis\b", "rice chips",
            "a misspelling in a start state, not in an instruction (instructions keep theirs)"),
    Rewrite(r"(^|,)\s*chips\b", r"\1 blue chip bag",
            "an unspecified bag of chips (tasks 33 and 48, a distractor there): the plain blue chip bag, the one "
            "chip kind with no flavour of its own"),
)


@dataclass(frozen=True)
class Override:
    """A whole scene spec for one task whose cells cannot be read as they stand."""

    spec: str
    reason: str


TASK_OVERRIDES: dict[int, Override] = {
    56: Override("water bottle on far counter, pepsi on table, apple on close counter, tea on close counter, "
                 "sponge on far counter, energy bar on table, grapefruit soda on table",
                 "the instruction asks for the grapefruit soda but the env cell (copied from task 41, the "
                 "'something hydrating' task this one mirrors) has none; one is added on the table, where "
                 "tasks 64-66 keep it, so the task tests phrasing as its family intends, not absence"),
    83: Override("robot at table, sponge on far counter, apple on close counter",
                 "both cells are empty; the scene is that of the block's first row (task 80), and the robot "
                 "starts at the table, the one start its block (80: operator, 81: far counter, 82: close counter "
                 "with the sponge in hand) does not already use"),
    85: Override("coke on table, sponge on far counter",
                 "both cells are empty; 'something on the table' becomes a coke can, with a sponge elsewhere that "
                 "must not be thrown away; the robot starts with the operator"),
    86: Override("energy bar on close counter",
                 "both cells are empty; 'something on the table or the counter' becomes an energy bar on the "
                 "close counter (the catalog's 'counter'), so the robot must look in more than one place; the "
                 "robot starts with the operator"),
}


class TranslationError(ValueError):
    """A SayCan start-state cell this layer has no reading for."""


def _normal(cell: str) -> str:
    return " ".join(cell.lower().split())


def translate_robot_start(cell: str) -> str:
    """The robot clauses for a robot-start cell (see :data:`ROBOT_START`)."""
    key = _normal(cell)
    if key not in ROBOT_START:
        raise TranslationError(f"no translation for robot start state {cell!r}; known: {sorted(ROBOT_START)}")
    return ROBOT_START[key]


def translate_env_start(cell: str) -> str:
    """The env-start cell with :data:`ENV_REWRITES` applied (lower-cased; commas and counts left as they are)."""
    text = _normal(cell)
    for rewrite in ENV_REWRITES:
        text = re.sub(rewrite.pattern, rewrite.replacement, text)
    return " ".join(text.split())


def _held_kind(clause: str) -> str | None:
    match = re.fullmatch(r"(?:with )?(.+?) in (?:the )?(?:right |left )?hand", clause.strip())
    return resolve_kind(match[1]) if match else None


def translate_start_state(robot_cell: str, env_cell: str) -> str:
    """One spec string from a robot-start cell and an env-start cell (robot clauses first)."""
    robot = translate_robot_start(robot_cell)
    env = translate_env_start(env_cell)
    held = {k for k in map(_held_kind, robot.split(",")) if k}
    env_clauses = [c for c in env.split(",") if c.strip() and _held_kind(c) not in held]
    return ", ".join([robot, *(c.strip() for c in env_clauses)])


def scene_spec_text_for(task: SayCanTask) -> str:
    """The scene spec string for a SayCan task: its override if it has one, else its translated cells."""
    if task.id in TASK_OVERRIDES:
        return TASK_OVERRIDES[task.id].spec
    return translate_start_state(task.robot_start, task.env_start)


def scene_spec_for(task: SayCanTask) -> SceneSpec:
    """The parsed :class:`SceneSpec` of a SayCan task."""
    return parse_scene_spec(scene_spec_text_for(task))
