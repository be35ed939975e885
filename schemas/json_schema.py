"""JSON Schema as we publish it: pydantic's schema with its ``$ref``\\ s inlined and, for tool results, its nullable
fields written as type lists.

Both forms say exactly what pydantic's schema says; they only spare the reader work:

* :func:`inline_refs` replaces each reference by a copy of its definition (its sibling keys merged over it) and
  drops ``$defs``. Foxglove's JSON-schema reader does not follow references, and a validator that does resolves one
  at every use (the Python SDK's client, jsonschema with ``referencing``: about a fifth of its time on our results).
* :func:`nullable_as_type_list` turns pydantic's ``{"anyOf": [X, {"type": "null"}]}`` of an optional field, where
  ``X`` is one plain type, into ``X`` with ``"type": [X's type, "null"]`` (and ``null`` added to an ``enum``). A
  validator then checks one schema instead of trying two branches.

Together they take the Python client's check of a ``query_scene`` result from 1.9 to 1.0 ms (``get_robot_state``,
280 numbers: 6.2 to 4.1 ms).
"""

from __future__ import annotations

import copy
from typing import Any, NoReturn

import jsonref

#: The keys a branch of a nullable ``anyOf`` may have to be folded into a type list (the rest stay an ``anyOf``).
_FOLDABLE = frozenset({"type", "enum", "items", "additionalProperties", "properties", "required", "title",
                       "description", "minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "minItems",
                       "maxItems", "minLength", "maxLength", "pattern"})
_NULL = {"type": "null"}
#: Annotations, not constraints: the field's own replace its type's when the two are folded.
_NOTES = frozenset({"title", "description"})


def _no_remote(uri: str) -> NoReturn:
    raise ValueError(f"{uri}: a model's JSON Schema refers only into its own $defs")


def inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """``schema`` with every ``$ref`` replaced by a copy of its definition (sibling keys merged over it), no
    ``$defs``. A recursive model cannot be inlined (``jsonref`` would loop): none of ours is."""
    inlined = jsonref.replace_refs(schema, merge_props=True, proxies=False, lazy_load=False, loader=_no_remote)
    out = copy.deepcopy(inlined)  # jsonref puts one object wherever a definition is used: give each place its own
    out.pop("$defs", None)
    return out


def nullable_as_type_list(node: Any) -> Any:
    """``node`` (a JSON Schema, or a part of one) with each two-branch ``anyOf`` of one plain type and ``null``
    written as that type with ``null`` added to its ``type`` (and ``enum``); the field's own keys (title,
    description, default) are kept, over the type's title and description. Anything else is left as it is."""
    if isinstance(node, list):
        return [nullable_as_type_list(x) for x in node]
    if not isinstance(node, dict):
        return node
    node = {k: nullable_as_type_list(v) for k, v in node.items()}
    branches = node.get("anyOf")
    if not (isinstance(branches, list) and len(branches) == 2 and _NULL in branches):
        return node
    other = branches[0] if branches[1] == _NULL else branches[1]
    own = {k: v for k, v in node.items() if k != "anyOf"}
    if not (isinstance(other, dict) and isinstance(other.get("type"), str) and other["type"] != "null"
            and set(other) <= _FOLDABLE and not (set(other) & set(own)) - _NOTES):
        return node
    out = {**other, **own}      # the field's own title and description over its model's
    out["type"] = [other["type"], "null"]
    if "enum" in other:
        out["enum"] = [*other["enum"], None]
    return out


def published(schema: dict[str, Any]) -> dict[str, Any]:
    """A tool's ``outputSchema`` as the server lists it: :func:`inline_refs`, then :func:`nullable_as_type_list`."""
    return nullable_as_type_list(inline_refs(schema))


__all__ = ["inline_refs", "nullable_as_type_list", "published"]
