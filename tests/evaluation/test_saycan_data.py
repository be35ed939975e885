"""The packaged SayCan files and their loader."""

from __future__ import annotations

from importlib.resources import files

from ctm_mcp.evaluation.saycan import FAMILIES, FAMILY_NAMES, load_saycan_plans, load_saycan_tasks


def test_101_tasks_in_file_order() -> None:
    tasks = load_saycan_tasks()
    assert [t.id for t in tasks] == list(range(1, 102))


def test_families_are_carried_down_their_blocks() -> None:
    tasks = load_saycan_tasks()
    for label, name, first, last in FAMILIES:
        block = tasks[first - 1:last]
        assert {t.family for t in block} == {name}
        assert {t.family_label for t in block} == {label}
    assert FAMILY_NAMES == ("Crowd-Sourced", "Long-Horizon", "NL Verbs", "Structured Language", "NL Nouns",
                            "Embodiment", "NL Single Primitive")
    assert [sum(t.family == n for t in tasks) for n in FAMILY_NAMES] == [15, 15, 15, 15, 15, 11, 15]


def test_notes_are_kept_without_their_marker() -> None:
    notes = {t.id: t.note for t in load_saycan_tasks() if t.note}
    assert notes == {11: "purposeful misspelling", 13: "purposeful grammar", 15: "purposeful misspelling",
                     47: "Mirror Verb synonyms"}


def test_instructions_are_verbatim_misspellings_included() -> None:
    tasks = {t.id: t for t in load_saycan_tasks()}
    assert tasks[11].instruction == "Please, move the ppsi to the close cuonter"
    assert tasks[15].instruction == "Would you throw away the bag of chpis for me?"
    assert tasks[59].instruction == "How would you pick up the jalepeno chips and move it to the trash can?"
    assert tasks[8].instruction == "Redbull is my faviorite drink, can I have a one please?"
    assert tasks[88].instruction == "Put the coke can in the your gripper"


def test_row_52_is_repaired_and_says_so() -> None:
    tasks = {t.id: t for t in load_saycan_tasks()}
    t = tasks[52]
    assert t.robot_start == "with operator"
    assert t.robot_start_raw == t.instruction
    assert len(t.repairs) == 1 and "with operator" in t.repairs[0]
    assert all(not other.repairs for other in tasks.values() if other.id != 52)


def test_raw_cells_are_kept() -> None:
    tasks = {t.id: t for t in load_saycan_tasks()}
    assert tasks[33].env_start_raw == 'coke can on table, chips on table, "trash empty"'
    assert tasks[31].env_start == "apple on close counter,"
    assert tasks[87].robot_start == "In front of table,"
    assert {t.id for t in tasks.values() if not t.env_start} == {78, 83, 85, 86, 95, 96}


def test_plan_file_reads() -> None:
    plans = load_saycan_plans()
    assert len(plans) == 99
    assert plans[0].steps[0] == "go to the table" and plans[0].steps[-1] == "done"
    assert all(p.steps and p.steps[-1].startswith("done") for p in plans)
    # one row's last step runs on into stray text; it is kept as the file has it
    assert [p.steps[-1] for p in plans if p.steps[-1] != "done"] == ["done, I opened a sprite earlier"]


def test_data_ships_with_its_attribution() -> None:
    folder = files("ctm_mcp.evaluation").joinpath("data", "saycan")
    text = folder.joinpath("ATTRIBUTION.md").read_text(encoding="utf-8")
    for needle in ("CC BY 4.0", "Ahn", "Do As I Can, Not As I Say", "say-can/say-can.github.io"):
        assert needle in text
