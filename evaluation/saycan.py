"""The 101 SayCan evaluation instructions (Ahn et al., 2022), read from the package's copy of the dataset.

The files sit in ``data/saycan/`` beside this module (see ``ATTRIBUTION.md`` there: CC BY 4.0). They are read as
they are; this module records how it reads their quirks:

* The family label stands only on the first row of each block. It is carried down the block; :data:`FAMILIES`
  maps each label to the paper's family name, and the blocks must fall on the paper's row ranges.
* A non-first row of a block may hold a note in the family column (``*note purposeful misspelling``,
  ``Mirror Verb synonyms``); it becomes :attr:`SayCanTask.note`, without the ``*note`` marker.
* Instructions are kept verbatim, misspellings included (they are deliberate test cases).
* In the plan file, one row's last step runs on into stray text (``4. done, I opened a sprite earlier.``); plan
  steps are kept as the file has them.
* Task 52's robot-start cell repeats its instruction. It is read as ``with operator`` (every other row of its
  block says so) and the repair is listed in :attr:`SayCanTask.repairs`.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from importlib.resources import files

DATA_PACKAGE = "ctm_mcp.evaluation"
INITIAL_CONDITIONS_FILE = "saycan_initial_condition_for_dataset_v0.tsv"
PLANS_FILE = "saycan_plan_v0_l.tsv"

#: (label as it stands in the file, the paper's family name, first task id, last task id), in file order.
FAMILIES: tuple[tuple[str, str, int, int], ...] = (
    ('Context / Disturbances = No "How would you"', "Crowd-Sourced", 1, 15),
    ("Multiple", "Long-Horizon", 16, 30),
    ("Abstract Task Specification: Verb synonyms", "NL Verbs", 31, 45),
    ("Structured Language", "Structured Language", 46, 60),
    ("Abstract Task Specification: Noun synonyms", "NL Nouns", 61, 75),
    ("Embodiment", "Embodiment", 76, 86),
    ("Abstract Task Specification: Single", "NL Single Primitive", 87, 101),
)
FAMILY_NAMES: tuple[str, ...] = tuple(f[1] for f in FAMILIES)

_REPAIRED_ROBOT_START = {52: "with operator"}


class SayCanDataError(ValueError):
    """The packaged SayCan files do not read as this module expects (wrong shape, family, or row count)."""


@dataclass(frozen=True)
class SayCanTask:
    """One SayCan evaluation instruction with its start-state cells, as the file gives them."""

    id: int                      # 1..101, in file order
    family: str                  # the paper's family name, e.g. "NL Nouns"
    family_label: str            # the label as it stands in the file
    instruction: str             # verbatim, misspellings kept
    robot_start: str             # the robot-start cell after repair (stripped)
    env_start: str               # the env-start cell (stripped, otherwise verbatim)
    robot_start_raw: str         # the robot-start cell exactly as in the file
    env_start_raw: str           # the env-start cell exactly as in the file
    note: str | None = None      # e.g. "purposeful misspelling"
    repairs: tuple[str, ...] = ()


@dataclass(frozen=True)
class SayCanPlan:
    """One instruction -> plan pair of the SayCan plan file (a style reference, not a gold set)."""

    instruction: str
    steps: tuple[str, ...]       # "go to the table", "pick up the energy bar", ..., "done"


def _read_rows(name: str) -> list[list[str]]:
    text = files(DATA_PACKAGE).joinpath("data", "saycan", name).read_text(encoding="utf-8")
    rows = list(csv.reader(text.splitlines(), delimiter="\t", quoting=csv.QUOTE_NONE))
    return [row for row in rows if any(cell.strip() for cell in row)]


def load_saycan_tasks() -> list[SayCanTask]:
    """The 101 SayCan evaluation tasks, ids 1..101 in file order, families carried down each block."""
    rows = _read_rows(INITIAL_CONDITIONS_FILE)
    header, body = rows[0], rows[1:]
    if [h.strip() for h in header] != ["Task Family", "Query", "Robot Start State", "Env Start State"]:
        raise SayCanDataError(f"unexpected header in {INITIAL_CONDITIONS_FILE}: {header}")
    labels = {label: (name, first, last) for label, name, first, last in FAMILIES}
    tasks: list[SayCanTask] = []
    current: tuple[str, str] | None = None
    for task_id, row in enumerate(body, start=1):
        if len(row) != 4:
            raise SayCanDataError(f"task {task_id}: expected 4 tab-separated cells, got {len(row)}: {row}")
        family_cell, instruction, robot_raw, env_raw = row
        note = None
        if family_cell.strip() in labels:
            label = family_cell.strip()
            name, first, _ = labels[label]
            if task_id != first:
                raise SayCanDataError(f"family {label!r} starts at task {task_id}, expected {first}")
            current = (name, label)
        elif family_cell.strip():
            note = re.sub(r"^\*\s*note\s*", "", family_cell.strip(), flags=re.IGNORECASE)
        if current is None:
            raise SayCanDataError(f"task {task_id} comes before any family label")
        robot, repairs = robot_raw.strip(), tuple[str, ...]()
        if task_id in _REPAIRED_ROBOT_START:
            if robot.lower() != instruction.strip().lower():
                raise SayCanDataError(f"task {task_id}: the known malformed robot-start cell has changed: {robot!r}")
            robot = _REPAIRED_ROBOT_START[task_id]
            repairs = (f"robot start state repeated the instruction ({robot_raw.strip()!r}); read as {robot!r}",)
        tasks.append(SayCanTask(task_id, current[0], current[1], instruction.strip(), robot, env_raw.strip(),
                                robot_raw, env_raw, note, repairs))
    if len(tasks) != 101:
        raise SayCanDataError(f"expected 101 tasks in {INITIAL_CONDITIONS_FILE}, read {len(tasks)}")
    for _, name, first, last in FAMILIES:
        if {t.family for t in tasks[first - 1:last]} != {name}:
            raise SayCanDataError(f"tasks {first}..{last} are not all in family {name!r}")
    return tasks


def load_saycan_plans() -> list[SayCanPlan]:
    """The plan file's instruction -> plan pairs, in file order (99 rows; some instructions repeat)."""
    rows = _read_rows(PLANS_FILE)
    plans = []
    for row in rows[1:]:
        instruction, output = row[0].strip(), row[1].strip()
        steps = [s.strip(" .") for s in re.split(r"(?:^|,)\s*\d+\.\s*", output)]
        plans.append(SayCanPlan(instruction, tuple(s for s in steps if s)))
    return plans
