"""The scene text-spec parser: SayCan start states, robot clauses, naming, errors, round trip."""

from __future__ import annotations

import pytest

from ctm_mcp.robot.catalog import LOCATIONS, OBJECT_KINDS
from ctm_mcp.robot.scene_spec import (
    HeldObject,
    ObjectPlacement,
    SceneSpec,
    SceneSpecError,
    _build_kind_forms,
    instance_name,
    parse_scene_spec,
    resolve_kind,
    resolve_location,
)


def placed(spec: SceneSpec) -> list[tuple[str, str, str]]:
    return [(o.name, o.kind, o.location) for o in spec.objects]


# --- SayCan start states, as the file writes them -----------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("pepsi on table, 7up on table", [("pepsi", "pepsi", "table"), ("7up", "7up", "table")]),
    ("pepsi can on table", [("pepsi", "pepsi", "table")]),
    ("three cokes on the table", [("coke", "coke", "table"), ("coke_2", "coke", "table"), ("coke_3", "coke", "table")]),
    ("coke on table and sponge on far counter", [("coke", "coke", "table"), ("sponge", "sponge", "far counter")]),
    ("apple, jalapeno chips, multigrain chips, and tea on close counter",
     [("apple", "apple", "close counter"), ("jalapeno_chips", "jalapeno chips", "close counter"),
      ("multigrain_chips", "multigrain chips", "close counter"), ("tea", "tea", "close counter")]),
    ("two cokes on table, and one 7up",
     [("coke", "coke", "table"), ("coke_2", "coke", "table"), ("7up", "7up", "table")]),
    ("a pepsi, 7up, and coke, and another coke on table",
     [("pepsi", "pepsi", "table"), ("7up", "7up", "table"), ("coke", "coke", "table"), ("coke_2", "coke", "table")]),
    ("7up and apple on table, rice chips and tea on close counter",
     [("7up", "7up", "table"), ("apple", "apple", "table"), ("rice_chips", "rice chips", "close counter"),
      ("tea", "tea", "close counter")]),
    ("water bottle, sponge on far counter",
     [("water_bottle", "water bottle", "far counter"), ("sponge", "sponge", "far counter")]),
    ("rxbar chocolate on table, water bottle on far counter, sponge on far counters, blue chip bag on near counter ",
     [("energy_bar", "energy bar", "table"), ("water_bottle", "water bottle", "far counter"),
      ("sponge", "sponge", "far counter"), ("blue_chip_bag", "blue chip bag", "close counter")]),
    ("apple on close counter, ", [("apple", "apple", "close counter")]),
    ("red bull on table, 7up on the table", [("redbull", "redbull", "table"), ("7up", "7up", "table")]),
    ("multgrain chips on close counter", [("multigrain_chips", "multigrain chips", "close counter")]),
    ("lime soda on far counter, sponge on far counter, water on far counter",
     [("lime_soda", "lime soda", "far counter"), ("sponge", "sponge", "far counter"),
      ("water_bottle", "water bottle", "far counter")]),
    ("water bottle on the far counter, apple on the close counter, energy bar on the table",
     [("water_bottle", "water bottle", "far counter"), ("apple", "apple", "close counter"),
      ("energy_bar", "energy bar", "table")]),
])
def test_saycan_start_states(text: str, expected: list[tuple[str, str, str]]) -> None:
    spec = parse_scene_spec(text)
    assert placed(spec) == expected
    assert spec.robot_at == "user"
    assert spec.holding == ()
    assert all(o.region == "front" for o in spec.objects)


def test_empty_and_nav_only_are_empty_worlds() -> None:
    for text in ("", "   ", "nav only", "Nav Only", "nav only, robot at table", ",,"):
        spec = parse_scene_spec(text)
        assert spec.objects == () and spec.holding == ()
    assert parse_scene_spec("nav only, robot at table").robot_at == "table"


# --- the grammar's details ----------------------------------------------------------------------------------------

def test_counts_words_and_digits() -> None:
    assert len(parse_scene_spec("ten apples on table").objects) == 10
    assert len(parse_scene_spec("4 apples on table").objects) == 4
    assert len(parse_scene_spec("an apple on table, a coke on table, one pepsi on table").objects) == 3
    assert len(parse_scene_spec("two coke on table").objects) == 2       # count decides, plural or not
    assert len(parse_scene_spec("cokes on table").objects) == 1
    assert len(parse_scene_spec("the two cokes on the table").objects) == 2


def test_case_whitespace_and_punctuation_are_tolerated() -> None:
    a = parse_scene_spec("  Coke   ON   the Table ,, Sponge on FAR counter,  ")
    b = parse_scene_spec("coke on table; sponge on far counter")
    assert a == b == parse_scene_spec("coke on table, sponge on far counter")


def test_aliases_plurals_and_suffixes() -> None:
    assert resolve_kind("Coke Can") == "coke"
    assert resolve_kind("coke cans") == "coke"
    assert resolve_kind("7up can") == "7up"
    assert resolve_kind("sponge can") == "sponge"              # a stray suffix is dropped when the rest is a kind
    assert resolve_kind("water bottles") == "water bottle"
    assert resolve_kind("multigrain chips bag") == "multigrain chips"
    assert resolve_kind("the jalapeno chip bag") == "jalapeno chips"
    assert resolve_location("the near counter") == "close counter"
    assert resolve_location("Trash") == "trash can"
    assert resolve_location("me") == "user"


def test_every_catalog_name_and_alias_resolves_to_its_own_kind() -> None:
    for kind in OBJECT_KINDS.values():
        for surface in (kind.name, *kind.aliases):
            assert resolve_kind(surface) == kind.name, surface
    for loc in LOCATIONS.values():
        for surface in (loc.name, *loc.aliases):
            assert resolve_location(surface) == loc.name, surface


def test_no_surface_form_names_two_kinds() -> None:
    claims: dict[str, set[str]] = {}
    for kind in OBJECT_KINDS.values():
        for surface in (kind.name, *kind.aliases):
            for form in (surface, surface if surface.endswith("s") else surface + "s"):
                claims.setdefault(form.lower(), set()).add(kind.name)
    assert {f: k for f, k in claims.items() if len(k) > 1} == {}
    assert set(_build_kind_forms().values()) == set(OBJECT_KINDS)


def test_bins_take_in() -> None:
    spec = parse_scene_spec("coke in trash can, pepsi in the trash")
    assert [o.location for o in spec.objects] == ["trash can", "trash can"]


def test_regions() -> None:
    spec = parse_scene_spec("coke on table at back, pepsi on table at the left, 7up on table at center, "
                            "apple on table at right, tea on table at front, sponge on table")
    assert [o.region for o in spec.objects] == ["back", "left", "center", "right", "front", "front"]


def test_shared_location_carries_its_region() -> None:
    spec = parse_scene_spec("coke, pepsi on table at back, sponge on far counter, apple")
    assert [(o.location, o.region) for o in spec.objects] == [
        ("table", "back"), ("table", "back"), ("far counter", "front"), ("far counter", "front")]


def test_a_location_given_later_wins_over_an_earlier_one() -> None:
    spec = parse_scene_spec("coke on table, pepsi, sponge on far counter")
    assert [o.location for o in spec.objects] == ["table", "far counter", "far counter"]


def test_robot_clause() -> None:
    assert parse_scene_spec("coke on table").robot_at == "user"
    assert parse_scene_spec("robot at table, coke on table").robot_at == "table"
    assert parse_scene_spec("coke on table, robot at the near counter").robot_at == "close counter"
    assert parse_scene_spec("robot at far counter, robot at far counters").robot_at == "far counter"


def test_held_objects() -> None:
    spec = parse_scene_spec("robot at table, coke in hand")
    assert spec.holding == (HeldObject("coke", "coke", "right"),)
    assert spec.objects == ()
    spec = parse_scene_spec("holding a sponge, coke in left hand, apple on table")
    assert spec.holding == (HeldObject("sponge", "sponge", "right"), HeldObject("coke", "coke", "left"))
    assert placed(spec) == [("apple", "apple", "table")]
    spec = parse_scene_spec("coke in hand, pepsi in the right hand")      # explicit hands are served first
    assert spec.holding == (HeldObject("coke", "coke", "left"), HeldObject("pepsi", "pepsi", "right"))
    assert parse_scene_spec("holding pepsi in left hand").holding == (HeldObject("pepsi", "pepsi", "left"),)
    assert parse_scene_spec("coke can in hand").holding[0].kind == "coke"


def test_held_objects_share_the_numbering() -> None:
    spec = parse_scene_spec("coke in hand, two cokes on table")
    assert spec.holding[0].name == "coke"
    assert [o.name for o in spec.objects] == ["coke_2", "coke_3"]
    spec = parse_scene_spec("coke on table, coke in left hand, coke on far counter")
    assert [o.name for o in spec.objects] == ["coke", "coke_3"]
    assert spec.holding[0].name == "coke_2"
    assert spec.names == ("coke", "coke_3", "coke_2")


def test_instance_names() -> None:
    assert instance_name("coke", 1) == "coke"
    assert instance_name("coke", 3) == "coke_3"
    assert instance_name("water bottle", 1) == "water_bottle"
    assert instance_name("water bottle", 2) == "water_bottle_2"
    spec = parse_scene_spec("two water bottles on table, a 7up on table, 7up on user")
    assert [o.name for o in spec.objects] == ["water_bottle", "water_bottle_2", "7up", "7up_2"]


# --- errors -------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("text, quoted", [
    ("ppsi on table", "'ppsi'"),
    ("coke on tabel", "'tabel'"),
    ("coke on table, banana on table", "'banana'"),
    ("robot at moon", "'moon'"),
    ('coke on table, "trash empty"', "trash empty"),
    ("coke", "'coke'"),                                      # no location anywhere
    ("coke at table", "'coke at table'"),
    ("coke on table at top", "'coke on table at top'"),
    ("coke at back", "'coke at back'"),
    ("coke on", "'coke on'"),
    ("zero cokes on table", "zero"),
    ("0 cokes on table", "'0 cokes on table'"),
    ("two cokes in hand", "'two cokes in hand'"),
    ("coke in hand, pepsi in hand, 7up in hand", "two hands"),
    ("coke in left hand, pepsi in left hand", "'pepsi in left hand'"),
    ("nav only, coke on table", "'nav only, coke on table'"),
    ("robot at table, robot at user", "'table'"),
    ("robot table", "'robot table'"),
    ("the on table", "'the on table'"),
])
def test_errors_quote_the_offending_text(text: str, quoted: str) -> None:
    with pytest.raises(SceneSpecError) as err:
        parse_scene_spec(text)
    assert quoted in str(err.value)
    assert isinstance(err.value, ValueError)


def test_unknown_words_list_what_is_known_and_suggest() -> None:
    with pytest.raises(SceneSpecError) as err:
        parse_scene_spec("ppsi on table")
    message = str(err.value)
    assert "did you mean 'pepsi'" in message
    for name in (*OBJECT_KINDS, *LOCATIONS):
        assert name in message
    with pytest.raises(SceneSpecError, match="did you mean 'far counter'"):
        parse_scene_spec("coke on far countr")


# --- round trip ---------------------------------------------------------------------------------------------------

ROUND_TRIP = [
    "", "nav only", "robot at table", "three cokes on the table", "two cokes on table, and one 7up",
    "a pepsi, 7up, and coke, and another coke on table", "coke on table at back, pepsi on far counter at left",
    "robot at table, coke in hand, apple on table", "coke in hand, coke on table, coke in left hand",
    "coke on table, coke in left hand, coke on far counter, pepsi in hand",
    "coke in trash can, sponge on user at center", "robot at near counter, sponge in hand, apple on near counter",
    "apple, jalapeno chips, multigrain chips, and tea on close counter",
]


@pytest.mark.parametrize("text", ROUND_TRIP)
def test_canonical_round_trips(text: str) -> None:
    spec = parse_scene_spec(text)
    canonical = spec.canonical()
    assert parse_scene_spec(canonical) == spec
    assert parse_scene_spec(canonical).canonical() == canonical


def test_canonical_text_reads_plainly() -> None:
    assert parse_scene_spec("").canonical() == "robot at user, nav only"
    assert (parse_scene_spec("two cokes on table at back, coke in trash, sponge in left hand").canonical()
            == "robot at user, coke on table at back, coke on table at back, coke in trash can, sponge in left hand")


def test_canonical_refuses_names_no_text_could_give() -> None:
    spec = SceneSpec(objects=(ObjectPlacement("coke_2", "coke", "table"),))
    with pytest.raises(SceneSpecError, match="names"):
        spec.canonical()


def test_spec_is_frozen_and_hashable() -> None:
    spec = parse_scene_spec("coke on table")
    with pytest.raises(AttributeError):
        spec.robot_at = "table"  # type: ignore[misc]
    assert hash(spec) == hash(parse_scene_spec("coke on table"))
