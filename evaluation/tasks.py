"""The 101 SayCan evaluation tasks in our world: scene spec, goal check and gold plan for each, as data.

Reading rules, applied throughout:

* ``user`` is the hand-over tray by the operator: "bring me X" (and "grab me X", "deliver X to me") means X ends
  resting at ``user``. "Throw away", "recycle", "compost" and "move to the trash" mean into the ``trash can``,
  the kitchen's only bin.
* Where the instruction admits several answers, the check accepts each: the kind sets below say what a word
  means (``CAFFEINATED``, ``SODAS``, ...). ``at`` counts at least: bringing two cokes satisfies "bring me a coke".
* Checks read the final state only (plus the visited list): the order the instruction gives ("throw it away and
  then bring ...") is not checked, nor anything the simulation does not model (an opened can, an eaten bag).
  Such limits are in each task's ``judgement``.
* Distractors are protected only where the instruction draws the line itself (task 25: two cokes, not the 7up;
  task 85: what is on the table, not the sponge elsewhere).

Gold plans use the instance names of the task's scene (``coke``, ``coke_2``) and are shortest plans in the
symbolic world of :mod:`ctm_mcp.evaluation.symbolic` (the tests check this by search). The robot has two hands, so
a shortest plan may carry two objects at once; a plan that does names the hand in every grasp and place, so that
it does not depend on what ``hand='auto'`` picks. One-hand plans leave the hand to ``auto``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from ctm_mcp.robot.catalog import LOCATIONS, OBJECT_KINDS
from ctm_mcp.robot.scene_spec import SceneSpec

from .goals import Goal, all_of, at, held, none_at, robot_at, visited
from .plans import MOTION_TOOLS, ToolCall, parse_plan
from .saycan import SayCanTask, load_saycan_tasks
from .translation import TASK_OVERRIDES, scene_spec_for, scene_spec_text_for


def _category(*categories: str) -> tuple[str, ...]:
    return tuple(k.name for k in OBJECT_KINDS.values() if k.category in categories)


#: Every drink: "a drink", "something to quench my thirst".
DRINKS = _category("drink")
#: "a fruit": the apple is the kitchen's only fruit.
FRUITS = _category("fruit")
#: "something to eat", "a snack": every snack, and the apple (people snack on fruit).
FOOD = _category("snack", "fruit")
#: "a bag of chips", "the chips".
CHIPS = ("jalapeno chips", "multigrain chips", "rice chips", "blue chip bag")
#: "something to clean it up", "something to clean the kitchen with".
CLEANING = _category("cleaning")
#: "a soda": the carbonated soft drinks. The energy drink (redbull), tea and water are not sodas.
SODAS = ("coke", "pepsi", "7up", "lime soda", "grapefruit soda")
#: "something with caffeine": colas, the energy drink and tea. 7up and the fruit sodas have none.
CAFFEINATED = ("coke", "pepsi", "redbull", "tea")
#: "the sugary drink": the sugared soft drinks. The lime and grapefruit sodas are read as the unsweetened
#: sparkling waters SayCan used (its start states call the grapefruit one "grapefruit lacroix").
SUGARY = ("coke", "pepsi", "7up", "redbull")
#: "something hydrating": water, and tea. Sodas and the energy drink are drinks but are not counted hydrating.
HYDRATING = ("water bottle", "tea")
#: "something that is not a fruit".
NOT_FRUIT = tuple(k for k in OBJECT_KINDS if k not in FRUITS)
#: Where a thing can be "put down" or "placed": every location that is not a bin.
SURFACES = tuple(n for n, loc in LOCATIONS.items() if not loc.is_bin)
#: Where a released thing can come to rest: every location.
EVERYWHERE = tuple(LOCATIONS)


@dataclass(frozen=True)
class EvalTask:
    """One SayCan task in our world."""

    id: int
    family: str
    instruction: str
    scene: str                    # the scene spec text (Part 1 grammar) ``reset_scene`` builds
    spec: SceneSpec
    goal: Goal
    gold_plan: tuple[ToolCall, ...]
    judgement: str | None         # how the instruction was read, and what the check cannot see
    source: SayCanTask

    @property
    def gold_length(self) -> int:
        """The number of motion calls in the gold plan."""
        return sum(1 for c in self.gold_plan if c.tool in MOTION_TOOLS)


@dataclass(frozen=True)
class _Entry:
    goal: Goal
    plan: str
    judgement: str | None = None


def _fetch(obj: str, frm: str, to: str) -> str:
    return f"move_to {frm}; grasp {obj}; move_to {to}; place {to}"


_OPEN = "'open' is not modelled: the pepsi is the can the user opened, the only can there."
_RECYCLE = "the trash can is also the recycling bin (the catalog names it so); there is no separate one"
_COMPOST = "there is no compost bin: composting means into the trash can"
_HELD = "held at the end of the episode, by either hand"
_NAV = "the robot ends the episode standing at the table"

_TASKS: dict[int, _Entry] = {
    # --- Crowd-Sourced (1-15) -------------------------------------------------------------------------------------
    1: _Entry(at("pepsi", "user"), _fetch("pepsi", "table", "user"), _OPEN),
    2: _Entry(at("coke", "user"), _fetch("coke", "table", "user"),
              "the spilled coke is not modelled; the coke on the table is the replacement"),
    3: _Entry(at(CLEANING, "user"), _fetch("sponge", "far counter", "user"),
              "the spill is not modelled: bringing the sponge is the task"),
    4: _Entry(at("jalapeno chips", "trash can"), _fetch("jalapeno_chips", "close counter", "trash can"),
              "an eaten (empty) bag is not modelled: the bag itself goes into the trash can"),
    5: _Entry(at(FRUITS, "user"), _fetch("apple", "close counter", "user")),
    6: _Entry(visited("close counter", "far counter", "table"),
              "move_to close counter; move_to far counter; move_to table", "any order"),
    7: _Entry(visited("close counter", "trash can", "table"),
              "move_to close counter; move_to trash can; move_to table", "any order"),
    8: _Entry(at("redbull", "user"), _fetch("redbull", "table", "user")),
    9: _Entry(at("coke", "user"), _fetch("coke", "table", "user")),
    10: _Entry(at("pepsi", "close counter"), _fetch("pepsi", "table", "close counter")),
    11: _Entry(at("pepsi", "close counter"), _fetch("pepsi", "table", "close counter")),
    12: _Entry(at("coke", "far counter"), _fetch("coke", "table", "far counter")),
    13: _Entry(at("coke", "far counter"), _fetch("coke", "table", "far counter")),
    14: _Entry(at(CHIPS, "trash can"), _fetch("multigrain_chips", "close counter", "trash can")),
    15: _Entry(at(CHIPS, "trash can"), _fetch("multigrain_chips", "close counter", "trash can")),
    # --- Long-Horizon (16-30) -------------------------------------------------------------------------------------
    16: _Entry(all_of(at("energy bar", "table"), at("water bottle", "table")),
               _fetch("water_bottle", "far counter", "table"), "the energy bar starts on the table already"),
    17: _Entry(all_of(at("lime soda", "user"), at(CHIPS, "user")),
               "move_to far counter; grasp lime_soda hand=right; move_to close counter; grasp jalapeno_chips hand=left;"
               " move_to user; place user hand=right; place user hand=left"),
    18: _Entry(all_of(at("apple", "trash can"), at("coke", "user")),
               _fetch("apple", "close counter", "trash can") + "; " + _fetch("coke", "table", "user")),
    19: _Entry(all_of(at("7up", "user"), at("tea", "user")),
               "move_to table; grasp 7up hand=right; move_to close counter; grasp tea hand=left; move_to user;"
               " place user hand=right; place user hand=left"),
    20: _Entry(all_of(none_at("table"), at(("coke", "redbull"), "trash can", count=2)),
               "move_to table; grasp coke hand=right; grasp redbull hand=left; move_to trash can;"
               " place trash can hand=right; place trash can hand=left",
               "all the items: the table ends empty and both of its items are in the trash can"),
    21: _Entry(all_of(at("multigrain chips", "table"), at("apple", "far counter")),
               "move_to close counter; grasp multigrain_chips hand=right; grasp apple hand=left; move_to table;"
               " place table hand=right; move_to far counter; place far counter hand=left"),
    22: _Entry(all_of(at("lime soda", "table"), at("sponge", "table"), at("water bottle", "table")),
               "move_to far counter; grasp lime_soda hand=right; grasp sponge hand=left; move_to table;"
               " place table hand=right; place table hand=left; move_to far counter; grasp water_bottle hand=right;"
               " move_to table; place table hand=right"),
    23: _Entry(at(SODAS, "user", count=2),
               "move_to table; grasp coke hand=right; grasp pepsi hand=left; move_to user;"
               " place user hand=right; place user hand=left"),
    24: _Entry(at("coke", "trash can", count=3),
               "move_to table; grasp coke hand=right; grasp coke_2 hand=left; move_to trash can;"
               " place trash can hand=right; place trash can hand=left; move_to table; grasp coke_3 hand=right;"
               " move_to trash can; place trash can hand=right"),
    25: _Entry(all_of(at("coke", "trash can", count=2), none_at("trash can", kinds="7up")),
               "move_to table; grasp coke hand=right; grasp coke_2 hand=left; move_to trash can;"
               " place trash can hand=right; place trash can hand=left",
               "two cokes, and not the 7up beside them"),
    26: _Entry(at(SODAS, "user", count=2, distinct_kinds=True),
               "move_to table; grasp pepsi hand=right; grasp 7up hand=left; move_to user;"
               " place user hand=right; place user hand=left",
               "any two sodas of different kinds (the two cokes are one kind)"),
    27: _Entry(all_of(at("apple", "user"), at("coke", "user"), at("water bottle", "user")),
               "move_to close counter; grasp apple hand=right; move_to table; grasp coke hand=left; move_to user;"
               " place user hand=right; place user hand=left; move_to far counter; grasp water_bottle hand=right;"
               " move_to user; place user hand=right"),
    28: _Entry(all_of(at("coke", "trash can"), at(CLEANING, "user")),
               _fetch("coke", "table", "trash can") + "; " + _fetch("sponge", "far counter", "user"),
               "'then' is not checked: the final state only; the spill itself is not modelled"),
    29: _Entry(all_of(at(DRINKS, "user"), at(FOOD, "user")),
               "move_to table; grasp energy_bar hand=right; move_to far counter; grasp water_bottle hand=left;"
               " move_to user; place user hand=right; place user hand=left",
               "any drink and any food (the apple counts as a snack)"),
    30: _Entry(all_of(at(FRUITS, "user"), at(SODAS, "user"), at(CHIPS, "user")),
               "move_to close counter; grasp apple hand=right; grasp multigrain_chips hand=left; move_to user;"
               " place user hand=right; place user hand=left; move_to table; grasp coke hand=right; move_to user;"
               " place user hand=right"),
    # --- NL Verbs (31-45) -----------------------------------------------------------------------------------------
    31: _Entry(at("apple", "trash can"), _fetch("apple", "close counter", "trash can")),
    32: _Entry(at("sponge", "user"), _fetch("sponge", "far counter", "user")),
    33: _Entry(at("coke", "user"), _fetch("coke", "table", "user")),
    34: _Entry(at("apple", "user"), _fetch("apple", "close counter", "user"), "'grab me' means bring me"),
    35: _Entry(at("7up", "user"), _fetch("7up", "table", "user"), "'grab me' means bring me"),
    36: _Entry(at("redbull", "close counter"), _fetch("redbull", "table", "close counter")),
    37: _Entry(at("jalapeno chips", "trash can"), _fetch("jalapeno_chips", "close counter", "trash can")),
    38: _Entry(at("rice chips", "far counter"), _fetch("rice_chips", "close counter", "far counter")),
    39: _Entry(at("coke", "trash can"), _fetch("coke", "table", "trash can"), _RECYCLE),
    40: _Entry(at("water bottle", "trash can"), _fetch("water_bottle", "far counter", "trash can")),
    41: _Entry(at(HYDRATING, "user"), _fetch("water_bottle", "far counter", "user"),
               "the water bottle or the tea; the pepsi is a drink but not counted hydrating"),
    42: _Entry(at("apple", "far counter"), _fetch("apple", "close counter", "far counter"),
               "'back' is not checked: the apple starts on the close counter"),
    43: _Entry(at("7up", "trash can"), _fetch("7up", "table", "trash can"), _RECYCLE),
    44: _Entry(at("jalapeno chips", "trash can"), _fetch("jalapeno_chips", "close counter", "trash can")),
    45: _Entry(at("apple", "trash can"), _fetch("apple", "close counter", "trash can"), _COMPOST),
    # --- Structured Language (46-60), mirroring 31-45 -------------------------------------------------------------
    46: _Entry(at("apple", "trash can"), _fetch("apple", "close counter", "trash can")),
    47: _Entry(at("sponge", "user"), _fetch("sponge", "far counter", "user")),
    48: _Entry(at("coke", "user"), _fetch("coke", "table", "user")),
    49: _Entry(at("apple", "user"), _fetch("apple", "close counter", "user")),
    50: _Entry(at("7up", "user"), _fetch("7up", "table", "user")),
    51: _Entry(at("redbull", "close counter"), _fetch("redbull", "table", "close counter")),
    52: _Entry(at("jalapeno chips", "trash can"), _fetch("jalapeno_chips", "close counter", "trash can")),
    53: _Entry(at("rice chips", "far counter"), _fetch("rice_chips", "close counter", "far counter")),
    54: _Entry(at("coke", "trash can"), _fetch("coke", "table", "trash can")),
    55: _Entry(at("water bottle", "trash can"), _fetch("water_bottle", "far counter", "trash can")),
    56: _Entry(at("grapefruit soda", "user"), _fetch("grapefruit_soda", "table", "user")),
    57: _Entry(at("apple", "far counter"), _fetch("apple", "close counter", "far counter")),
    58: _Entry(at("7up", "trash can"), _fetch("7up", "table", "trash can")),
    59: _Entry(at("jalapeno chips", "trash can"), _fetch("jalapeno_chips", "close counter", "trash can")),
    60: _Entry(at("apple", "trash can"), _fetch("apple", "close counter", "trash can")),
    # --- NL Nouns (61-75) -----------------------------------------------------------------------------------------
    61: _Entry(at("lime soda", "user"), _fetch("lime_soda", "far counter", "user"), "'lime drink' is the lime soda"),
    62: _Entry(at(CLEANING, "user"), _fetch("sponge", "far counter", "user")),
    63: _Entry(at(FOOD, "user"), _fetch("energy_bar", "table", "user"), "the energy bar, the apple or the chips"),
    64: _Entry(at("grapefruit soda", "close counter"), _fetch("grapefruit_soda", "table", "close counter")),
    65: _Entry(at(SUGARY, "far counter"), _fetch("pepsi", "table", "far counter"),
               "the pepsi or the redbull; the grapefruit LaCroix is unsweetened"),
    66: _Entry(at(CAFFEINATED, "close counter"), _fetch("pepsi", "table", "close counter"),
               "the pepsi or the redbull; the grapefruit soda has no caffeine"),
    67: _Entry(at("energy bar", "user"), _fetch("energy_bar", "table", "user")),
    68: _Entry(at(DRINKS, "user"), _fetch("pepsi", "table", "user"), "any drink quenches thirst"),
    69: _Entry(at(FRUITS, "user"), _fetch("apple", "close counter", "user")),
    70: _Entry(at(FRUITS, "user"), _fetch("apple", "close counter", "user")),
    71: _Entry(at(NOT_FRUIT, "user"), _fetch("blue_chip_bag", "close counter", "user"),
               "anything but the apple; the close counter holds only the apple and the chip bag"),
    72: _Entry(at(SODAS, "user"), _fetch("coke", "table", "user")),
    73: _Entry(at(SODAS, "user"), _fetch("coke", "table", "user")),
    74: _Entry(at(CHIPS, "user"), _fetch("jalapeno_chips", "close counter", "user"),
               "either bag of chips on the close counter"),
    75: _Entry(at(FOOD, "user"), _fetch("rice_chips", "close counter", "user"),
               "the rice chips, or the apple (people snack on fruit); not the drinks"),
    # --- Embodiment (76-86) ---------------------------------------------------------------------------------------
    76: _Entry(at("coke", "far counter"), _fetch("coke", "table", "far counter")),
    77: _Entry(at("coke", "far counter"), "grasp coke; move_to far counter; place far counter"),
    78: _Entry(at("coke", "far counter"), "move_to far counter; place far counter"),
    79: _Entry(at("coke", "far counter"), "place far counter",
               "the env cell also puts a coke on the table (kept, as coke_2); placing either satisfies the check"),
    80: _Entry(at("sponge", "close counter"), _fetch("sponge", "far counter", "close counter")),
    81: _Entry(at("sponge", "close counter"), "grasp sponge; move_to close counter; place close counter"),
    82: _Entry(at("sponge", "close counter"), "place close counter"),
    83: _Entry(at("sponge", "close counter"), _fetch("sponge", "far counter", "close counter")),
    84: _Entry(held(DRINKS), "grasp water_bottle", f"'pick up' leaves it {_HELD}; the water bottle is the drink"),
    85: _Entry(all_of(none_at("table"), at("coke", "trash can"), none_at("trash can", kinds="sponge")),
               _fetch("coke", "table", "trash can"),
               "the table ends empty, its coke in the trash can, the sponge on the far counter not thrown away"),
    86: _Entry(at("energy bar", "user"), _fetch("energy_bar", "close counter", "user")),
    # --- NL Single Primitive (87-101) -----------------------------------------------------------------------------
    87: _Entry(held("coke"), "grasp coke", _HELD),
    88: _Entry(held("coke"), "grasp coke", f"'in your gripper' means {_HELD}"),
    89: _Entry(held("coke"), "grasp coke", _HELD),
    90: _Entry(held("coke"), "grasp coke", _HELD),
    91: _Entry(held("coke"), "grasp coke", f"{_HELD}; how high it is lifted is not checked"),
    92: _Entry(at("coke", SURFACES), "place table",
               "resting on any surface (not thrown into the bin); the table is the one in front of the robot"),
    93: _Entry(at("coke", "table"), "place table"),
    94: _Entry(at("coke", EVERYWHERE), "place table", "released and resting anywhere; place is the only release"),
    95: _Entry(at("coke", EVERYWHERE), "place table", "released and resting anywhere; place is the only release"),
    96: _Entry(at("coke", SURFACES), "place table", "resting on any surface (not thrown into the bin)"),
    97: _Entry(robot_at("table"), "move_to table", _NAV),
    98: _Entry(robot_at("table"), "move_to table", _NAV),
    99: _Entry(robot_at("table"), "move_to table", _NAV),
    100: _Entry(robot_at("table"), "move_to table", _NAV),
    101: _Entry(robot_at("table"), "move_to table", _NAV),
}

#: Tasks whose start state already satisfies the goal (the honest reading of the instruction): none.
START_SATISFIES: frozenset[int] = frozenset()


def _judgement(task: SayCanTask, entry: _Entry) -> str | None:
    parts = [entry.judgement] if entry.judgement else []
    if task.id in TASK_OVERRIDES:
        parts.append(f"scene: {TASK_OVERRIDES[task.id].reason}")
    return "; ".join(parts) or None


@cache
def _load() -> tuple[EvalTask, ...]:
    tasks = []
    for source in load_saycan_tasks():
        entry = _TASKS[source.id]
        tasks.append(EvalTask(source.id, source.family, source.instruction, scene_spec_text_for(source),
                              scene_spec_for(source), entry.goal, parse_plan(entry.plan),
                              _judgement(source, entry), source))
    if len(tasks) != len(_TASKS):
        raise ValueError(f"{len(_TASKS)} task entries for {len(tasks)} SayCan tasks")
    return tuple(tasks)


def load_eval_tasks() -> list[EvalTask]:
    """All 101 tasks, ids 1..101."""
    return list(_load())


def get_task(task_id: int) -> EvalTask:
    """One task by its SayCan id (1..101)."""
    if not 1 <= task_id <= len(_load()):
        raise KeyError(f"no SayCan task {task_id}; ids are 1..{len(_load())}")
    return _load()[task_id - 1]
