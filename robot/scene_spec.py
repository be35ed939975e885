"""Scene text specs: a short English description of a kitchen start state, parsed into a :class:`SceneSpec`.

The text follows the SayCan start states (``"pepsi on table, 7up on table"``, ``"three cokes on table"``,
``"apple, jalapeno chips, multigrain chips, and tea on close counter"``), plus clauses for the robot.

Grammar (case-insensitive; commas, semicolons and the word ``and`` separate clauses; extra whitespace, empty
clauses and trailing commas are ignored)::

    spec      := "" | clause ("," | ";" | "and") clause ...
    clause    := item | held | robot | "nav only"
    item      := [count] [the] KIND [("on" | "in") [the] LOCATION ["at" [the] REGION]]
    held      := [count] KIND "in" [the] ["right" | "left"] "hand"
               | "holding" [count] KIND ["in" [the] ("right" | "left") "hand"]
    robot     := "robot at" [the] LOCATION
    count     := a | an | one | another | two | ... | ten | 1 | 2 | ... | 10   (a held clause takes one object)
    REGION    := front | back | left | right | center

* ``KIND`` is a name or alias of :data:`ctm_mcp.robot.catalog.OBJECT_KINDS`, or its plural (``cokes``,
  ``water bottles``); a trailing ``can``/``cans``/``bag``/``bags`` is dropped when the rest names a kind
  (``pepsi can``). ``LOCATION`` is a name or alias of :data:`ctm_mcp.robot.catalog.LOCATIONS`.
* An item without a location shares the location (and region) of the **next** item that names one, as in
  ``"apple, tea, and chips on close counter"``; items after the last named location share that last one, as in
  ``"two cokes on table, and one 7up"`` (the 7up is on the table). A spec whose items name no location at all
  is an error.
* A count without a plural (``two coke``) and a plural without a count (``cokes on table``, one coke) are both
  accepted: the count alone decides how many.
* Regions: ``front`` (the default) is the strip along the edge the robot stands at, within reach; ``back`` is the
  far side, out of reach (for testing unreachable grasps); ``left``, ``right`` and ``center`` are as seen by the
  robot standing at the location's stand-off pose.
* ``robot at L`` starts the robot at L's stand-off pose (default: ``user``). Held objects go to the hand named,
  else to the right hand, else the left; explicit hands are assigned first.
* ``nav only`` (or the empty string) is an empty world; it cannot be combined with objects.
* Limits, checked before anything is expanded: at most :data:`MAX_SPEC_CHARS` characters, :data:`MAX_COUNT` objects
  per clause and :data:`MAX_OBJECTS` in all; the error names the limit.

Instances of one kind are named in spec order, held objects included: ``coke``, ``coke_2``, ``coke_3``; a kind
whose name has spaces gets underscores (``water_bottle``, ``water_bottle_2``), see :func:`instance_name`.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass
from typing import Literal, get_args

from ctm_mcp.schemas.vocabulary import HAND_FILL_ORDER, HeldBy

from .catalog import LOCATIONS, OBJECT_KINDS

Region = Literal["front", "back", "left", "right", "center"]

REGIONS: tuple[str, ...] = get_args(Region)
DEFAULT_REGION: Region = "front"
DEFAULT_ROBOT_AT = "user"

_COUNT_WORDS: dict[str, int] = {
    "a": 1, "an": 1, "one": 1, "another": 1, "two": 2, "three": 3, "four": 4, "five": 5,
    "six": 6, "seven": 7, "eight": 8, "nine": 9, "ten": 10,
}
_SUFFIXES = ("can", "cans", "bag", "bags")

#: Bounds on what a client may ask for, checked before anything is expanded or placed. Counts: the SayCan start
#: states ask for at most three of a kind; a surface region holds about six cans. Total: about what the four
#: surfaces and the bin hold when every region is used.
MAX_SPEC_CHARS = 4000
MAX_COUNT = 10
MAX_OBJECTS = 30
#: Wall-clock budget of one scene rebuild (s). Building a world takes well under a second, plus about 2.5 s for
#: each object the scene starts holding (it is picked up for real); anything slower is halted and refused.
RESET_BUDGET_S = 10.0


class SceneSpecError(ValueError):
    """A scene spec that cannot be parsed; the message quotes the offending text and lists what is known."""

    MAX_MESSAGE_CHARS = 600

    def __init__(self, message: str) -> None:
        # The message quotes client text, which may be long; a bounded message is still a clear one.
        if len(message) > self.MAX_MESSAGE_CHARS:
            message = message[: self.MAX_MESSAGE_CHARS - 1] + "…"
        super().__init__(message)


@dataclass(frozen=True)
class ObjectPlacement:
    """One object resting on a location at the start."""

    name: str
    kind: str
    location: str
    region: Region = DEFAULT_REGION


@dataclass(frozen=True)
class HeldObject:
    """One object the robot holds at the start."""

    name: str
    kind: str
    hand: HeldBy = "right"


@dataclass(frozen=True)
class SceneSpec:
    """A parsed start state: objects on locations, where the robot stands and what it holds."""

    objects: tuple[ObjectPlacement, ...] = ()
    robot_at: str = DEFAULT_ROBOT_AT
    holding: tuple[HeldObject, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        """Every object instance's name: the placed ones, then the held ones."""
        return tuple(o.name for o in self.objects) + tuple(h.name for h in self.holding)

    def canonical(self) -> str:
        """A canonical text that :func:`parse_scene_spec` turns back into this very spec.

        One clause per instance, the robot first: ``"robot at user, coke on table, coke on table at back,
        sponge in right hand"``; an empty world reads ``"robot at user, nav only"``. Bins read ``in`` (``coke in
        trash can``), the default region is left out. Clauses come in an order that reproduces the instance
        names; a spec built by hand whose names could not come from any text raises :class:`SceneSpecError`.
        """
        parts = [f"robot at {self.robot_at}"]
        for entry in _spec_order(self.objects, self.holding):
            if isinstance(entry, HeldObject):
                parts.append(f"{entry.kind} in {entry.hand} hand")
            else:
                preposition = "in" if LOCATIONS[entry.location].is_bin else "on"
                region = "" if entry.region == DEFAULT_REGION else f" at {entry.region}"
                parts.append(f"{entry.kind} {preposition} {entry.location}{region}")
        if not self.objects and not self.holding:
            parts.append("nav only")
        text = ", ".join(parts)
        if parse_scene_spec(text) != self:
            raise SceneSpecError(f"this SceneSpec has no text form: its names do not follow spec order: {self!r}")
        return text


def instance_name(kind: str, index: int) -> str:
    """The name of the ``index``-th (1-based) instance of ``kind``: ``coke``, ``coke_2``; spaces become ``_``."""
    base = kind.replace(" ", "_")
    return base if index == 1 else f"{base}_{index}"


def _plural(word: str) -> str:
    return word if word.endswith("s") else word + "s"


def _build_kind_forms() -> dict[str, str]:
    forms: dict[str, str] = {}
    for kind in OBJECT_KINDS.values():
        for surface in (kind.name, *kind.aliases):
            surface = " ".join(surface.lower().split())
            forms.setdefault(surface, kind.name)
            forms.setdefault(_plural(surface), kind.name)
    return forms


def _build_location_forms() -> dict[str, str]:
    forms: dict[str, str] = {}
    for loc in LOCATIONS.values():
        for surface in (loc.name, *loc.aliases):
            surface = " ".join(surface.lower().split())
            forms.setdefault(surface, loc.name)
            if surface.startswith("the "):
                forms.setdefault(surface[4:], loc.name)
    return forms


_KIND_FORMS = _build_kind_forms()
_LOCATION_FORMS = _build_location_forms()


def _known() -> str:
    return (f"Known object kinds: {', '.join(OBJECT_KINDS)}. Known locations: {', '.join(LOCATIONS)} "
            "(catalog aliases are accepted too).")


def _suggest(phrase: str, forms: dict[str, str]) -> str:
    close = difflib.get_close_matches(phrase, list(forms), n=3, cutoff=0.75)
    names = list(dict.fromkeys(forms[c] for c in close))
    return f" (did you mean {' or '.join(repr(n) for n in names)}?)" if names else ""


def _where(clause: str | None) -> str:
    return f" in {clause!r}" if clause else ""


def resolve_kind(phrase: str, clause: str | None = None) -> str:
    """The catalog kind a phrase names (``"Coke cans"`` -> ``"coke"``); :class:`SceneSpecError` if none.

    ``clause``, when given, is the text the phrase came from, quoted in the error message.
    """
    words = phrase.lower().split()
    if words and words[0] == "the":
        words = words[1:]
    text = " ".join(words)
    if text in _KIND_FORMS:
        return _KIND_FORMS[text]
    if len(words) > 1 and words[-1] in _SUFFIXES and " ".join(words[:-1]) in _KIND_FORMS:
        return _KIND_FORMS[" ".join(words[:-1])]
    raise SceneSpecError(f"unknown object kind {phrase.strip()!r}{_where(clause)}{_suggest(text, _KIND_FORMS)}. "
                         f"{_known()}")


def resolve_location(phrase: str, clause: str | None = None) -> str:
    """The catalog location a phrase names (``"the near counter"`` -> ``"close counter"``); see :func:`resolve_kind`."""
    text = " ".join(phrase.lower().split())
    if text.startswith("the "):
        text = text[4:]
    if text in _LOCATION_FORMS:
        return _LOCATION_FORMS[text]
    raise SceneSpecError(f"unknown location {phrase.strip()!r}{_where(clause)}{_suggest(text, _LOCATION_FORMS)}. "
                         f"{_known()}")


@dataclass
class _Item:
    """One clause naming objects, before locations are shared out and names given."""

    clause: str
    kind: str
    count: int
    held: bool
    hand: str | None = None
    location: str | None = None
    region: str | None = None


def _count_and_kind(words: list[str], clause: str) -> tuple[int, str]:
    count = 1
    if words and words[0] == "the":
        words = words[1:]
    if words and (words[0] in _COUNT_WORDS or (words[0].isascii() and words[0].isdigit())):
        word = words[0]
        # A count of many digits is over the limit before it is read as a number.
        count = _COUNT_WORDS[word] if word in _COUNT_WORDS else MAX_COUNT + 1 if len(word) > 6 else int(word)
        words = words[1:]
        if count < 1:
            raise SceneSpecError(f"a count must be at least one, in {clause!r}")
        if count > MAX_COUNT:
            shown = word if len(word) <= 12 else word[:12] + "…"
            raise SceneSpecError(f"at most {MAX_COUNT} objects per clause (the MAX_COUNT limit); a clause asks for "
                                 f"{shown}, in {clause!r}")
    if words and words[0] == "the":
        words = words[1:]
    if not words:
        raise SceneSpecError(f"no object kind in {clause!r}. {_known()}")
    return count, resolve_kind(" ".join(words), clause)


_HELD_RE = re.compile(r"^(?P<item>.+?) in (?:the )?(?:(?P<hand>right|left) )?hand$")
_HOLDING_RE = re.compile(r"^holding (?P<item>.+?)(?: in (?:the )?(?P<hand>right|left) hand)?$")


def _parse_clause(clause: str) -> _Item | tuple[str, str]:
    """An object clause as an :class:`_Item`; ``("robot", location)`` or ``("nav", "")`` for the others."""
    if clause == "nav only":
        return ("nav", "")
    words = clause.split()
    if words[0] == "robot":
        if len(words) < 3 or words[1] != "at":
            raise SceneSpecError(f"a robot clause reads 'robot at <location>', not {clause!r}. {_known()}")
        return ("robot", resolve_location(" ".join(words[2:]), clause))
    held = _HOLDING_RE.match(clause) or _HELD_RE.match(clause)
    if held:
        count, kind = _count_and_kind(held["item"].split(), clause)
        if count != 1:
            raise SceneSpecError(f"a hand holds one object; {clause!r} asks for {count}")
        return _Item(clause, kind, 1, held=True, hand=held["hand"])
    region = None
    if len(words) >= 3 and words[-1] in REGIONS and (words[-2] == "at" or words[-3:-1] == ["at", "the"]):
        region = words[-1]
        words = words[:-3] if words[-2] == "the" else words[:-2]
    split = next((i for i, w in enumerate(words) if w in ("on", "in") and i > 0), None)
    if split is None:
        if region is not None:
            raise SceneSpecError(f"a region follows a location ('coke on table at back'), in {clause!r}")
        if "at" in words:
            raise SceneSpecError(_bad_at(clause))
        count, kind = _count_and_kind(words, clause)
        return _Item(clause, kind, count, held=False)
    count, kind = _count_and_kind(words[:split], clause)
    rest = words[split + 1:]
    if "at" in rest:
        raise SceneSpecError(_bad_at(clause))
    if not rest:
        raise SceneSpecError(f"no location after {words[split]!r} in {clause!r}. {_known()}")
    location = resolve_location(" ".join(rest), clause)
    return _Item(clause, kind, count, held=False, location=location, region=region or DEFAULT_REGION)


def _bad_at(clause: str) -> str:
    return (f"cannot read {clause!r}: a location follows 'on' or 'in' ('coke on table'), and a region follows the "
            f"location as 'at <region>' with regions {', '.join(REGIONS)} ('coke on table at back')")


def _share_locations(items: list[_Item]) -> None:
    placed = [i for i in items if not i.held]
    last: _Item | None = None
    for n, item in enumerate(placed):
        if item.location is not None:
            last = item
            continue
        source = next((later for later in placed[n + 1:] if later.location is not None), last)
        if source is None:
            raise SceneSpecError(f"no location for {item.clause!r}: write e.g. '{item.clause} on table'. {_known()}")
        item.location, item.region = source.location, source.region


def _assign_hands(items: list[_Item]) -> None:
    held = [i for i in items if i.held]
    if len(held) > len(HAND_FILL_ORDER):
        raise SceneSpecError(f"the robot has two hands; the spec holds {len(held)}: {[i.clause for i in held]}")
    taken: set[str] = set()
    for item in held:
        if item.hand is not None:
            if item.hand in taken:
                raise SceneSpecError(f"the {item.hand} hand holds two objects, in {item.clause!r}")
            taken.add(item.hand)
    for item in held:
        if item.hand is None:
            item.hand = next(h for h in HAND_FILL_ORDER if h not in taken)
            taken.add(item.hand)


def parse_scene_spec(text: str) -> SceneSpec:
    """Parse a scene text spec (grammar in the module docstring) into a :class:`SceneSpec`.

    Raises :class:`SceneSpecError` (a ``ValueError``) for anything it cannot place, quoting the text.
    """
    if len(text) > MAX_SPEC_CHARS:
        raise SceneSpecError(f"a scene spec is at most {MAX_SPEC_CHARS} characters (the MAX_SPEC_CHARS limit); this "
                             f"one has {len(text)}")
    normal = " ".join(text.lower().split())
    clauses = [c.strip() for c in re.split(r"\s*(?:,|;|\band\b)\s*", normal)]
    items: list[_Item] = []
    robot_at: str | None = None
    nav_only = False
    for clause in filter(None, clauses):
        parsed = _parse_clause(clause)
        if isinstance(parsed, _Item):
            items.append(parsed)
        elif parsed[0] == "robot":
            if robot_at is not None and robot_at != parsed[1]:
                raise SceneSpecError(f"the robot stands at one place; {text!r} names {robot_at!r} and {parsed[1]!r}")
            robot_at = parsed[1]
        else:
            nav_only = True
    if nav_only and items:
        raise SceneSpecError(f"'nav only' is an empty world, but {text!r} also names {[i.clause for i in items]}")
    total = sum(item.count for item in items)
    if total > MAX_OBJECTS:
        raise SceneSpecError(f"a scene holds at most {MAX_OBJECTS} objects (the MAX_OBJECTS limit); this spec asks "
                             f"for {total}")
    _share_locations(items)
    _assign_hands(items)

    seen: dict[str, int] = {}
    objects: list[ObjectPlacement] = []
    holding: list[HeldObject] = []
    for item in items:
        for _ in range(item.count):
            seen[item.kind] = seen.get(item.kind, 0) + 1
            name = instance_name(item.kind, seen[item.kind])
            if item.held:
                holding.append(HeldObject(name, item.kind, item.hand))  # type: ignore[arg-type]
            else:
                objects.append(ObjectPlacement(name, item.kind, item.location, item.region))  # type: ignore[arg-type]
    return SceneSpec(tuple(objects), robot_at or DEFAULT_ROBOT_AT, tuple(holding))


def _instance_index(kind: str, name: str) -> int:
    base = kind.replace(" ", "_")
    if name == base:
        return 1
    suffix = name[len(base) + 1:] if name.startswith(base + "_") else ""
    return int(suffix) if suffix.isdigit() else 0


def _spec_order(objects: tuple[ObjectPlacement, ...],
                holding: tuple[HeldObject, ...]) -> list[ObjectPlacement | HeldObject]:
    """Interleave placed and held objects so that each kind's instances come in name order (placed ones first
    where the order is free)."""
    order: list[ObjectPlacement | HeldObject] = []
    i = j = 0
    while i < len(objects) or j < len(holding):
        if i < len(objects):
            o = objects[i]
            blocked = any(h.kind == o.kind and _instance_index(h.kind, h.name) < _instance_index(o.kind, o.name)
                          for h in holding[j:])
            if not blocked or j >= len(holding):
                order.append(o)
                i += 1
                continue
        order.append(holding[j])
        j += 1
    return order
