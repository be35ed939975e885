"""Figures of the architecture, read from the source with ``ast`` (nothing is imported):

    python bench/architecture.py [--json]

* import circles: strongly connected groups of ``ctm_mcp`` modules that import each other, counting imports inside
  functions too (a lazy import is still a dependency) but not those under ``if TYPE_CHECKING:``;
* the longest module, by lines;
* the files that spell out the motion-tool list: a tuple, list, set, dict (its keys) or ``Literal[...]`` holding
  every motion tool and no other tool, by string or by its ``TOOL_*`` constant (a table of every tool, such as the
  contract's argument models by tool, is not that list);
* the comparisons on a motion tool's name outside the tool registry (``robot/tools/``): ``==``, ``!=``, ``in``,
  ``not in`` with a motion tool's name (string or ``TOOL_*`` constant, alone or in a collection) on either side;
* the layer rules: ``robot/`` and ``ctm/`` import nothing of ``server/``, and of ``ctm/`` only ``ctm/training/``
  imports ``robot/``.

The package's folders are those pyproject.toml maps to ``ctm_mcp.*``; a module's name is its import name.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: Folder -> import package (as pyproject.toml's package-dir).
PACKAGE_DIRS = {"ctm_mcp": "ctm_mcp", "schemas": "ctm_mcp.schemas", "robot": "ctm_mcp.robot", "ctm": "ctm_mcp.ctm",
                "server": "ctm_mcp.server", "evaluation": "ctm_mcp.evaluation"}
MOTION_TOOL_NAMES = ("move_to", "grasp", "place")
MOTION_TOOL_CONSTANTS = ("TOOL_MOVE_TO", "TOOL_GRASP", "TOOL_PLACE")
OTHER_TOOL_NAMES = ("query_scene", "look", "get_robot_state", "stop", "resume", "reset_scene", "assess")
OTHER_TOOL_CONSTANTS = tuple(f"TOOL_{n.upper()}" for n in OTHER_TOOL_NAMES)
#: Where the motion tools are defined: the vocabulary names them, the registry holds their objects.
REGISTRY_PREFIXES = ("ctm_mcp.robot.tools",)
VOCABULARY = "ctm_mcp.schemas.vocabulary"


@dataclass
class Module:
    name: str
    path: Path
    tree: ast.Module
    lines: int
    is_package: bool


@dataclass
class Figures:
    circles: list[list[str]] = field(default_factory=list)
    longest: tuple[str, int] = ("", 0)
    files_naming_motion_tools: list[str] = field(default_factory=list)
    motion_tool_comparisons: list[str] = field(default_factory=list)   # "module:line"
    layer_violations: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, object]:
        return {"import_circles": len(self.circles), "circles": self.circles,
                "longest_module": {"name": self.longest[0], "lines": self.longest[1]},
                "files_naming_motion_tools": len(self.files_naming_motion_tools),
                "files": self.files_naming_motion_tools,
                "motion_tool_comparisons_outside_registry": len(self.motion_tool_comparisons),
                "comparisons": self.motion_tool_comparisons,
                "layer_violations": self.layer_violations}


def load_modules(root: Path = ROOT) -> dict[str, Module]:
    modules: dict[str, Module] = {}
    for folder, package in PACKAGE_DIRS.items():
        base = root / folder
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts]
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            name = ".".join([package, *parts])
            text = path.read_text(encoding="utf-8")
            modules[name] = Module(name, path, ast.parse(text, str(path)), text.count("\n") + (not text.endswith("\n")),
                                   is_package)
    return modules


def _type_checking_blocks(tree: ast.AST) -> set[int]:
    """ids of the statements under ``if TYPE_CHECKING:``."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for stmt in node.body:
                    out.update(id(n) for n in ast.walk(stmt))
    return out


def imports(module: Module, known: set[str]) -> set[str]:
    """The ``ctm_mcp`` modules ``module`` imports (the most specific known module each import names)."""
    skip = _type_checking_blocks(module.tree)
    package = module.name if module.is_package else module.name.rpartition(".")[0]
    out: set[str] = set()

    def add(name: str) -> None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name and name != module.name:
            out.add(name)

    for node in ast.walk(module.tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("ctm_mcp"):
                    add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if not source.startswith("ctm_mcp"):
                continue
            for alias in node.names:
                full = f"{source}.{alias.name}"
                add(full if full in known else source)
    return out


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            advanced = False
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                    advanced = True
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    out.append(sorted(group))
    return sorted(out)


def _docstrings(tree: ast.AST) -> set[int]:
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def _motion_tool_named(node: ast.AST) -> str | None:
    """The motion tool an expression names: a string constant or a ``TOOL_*`` constant."""
    if isinstance(node, ast.Constant) and node.value in MOTION_TOOL_NAMES:
        return str(node.value)
    name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
    if name in MOTION_TOOL_CONSTANTS:
        return MOTION_TOOL_NAMES[MOTION_TOOL_CONSTANTS.index(name)]
    return None


def _other_tool_named(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant) and node.value in OTHER_TOOL_NAMES:
        return True
    name = node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None
    return name in OTHER_TOOL_CONSTANTS


def _elements(node: ast.AST) -> list[ast.AST]:
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return list(node.elts)
    if isinstance(node, ast.Dict):
        return [k for k in node.keys if k is not None]
    if isinstance(node, ast.Subscript) and (getattr(node.value, "id", None) == "Literal"
                                            or getattr(node.value, "attr", None) == "Literal"):
        return _elements(node.slice) if isinstance(node.slice, ast.Tuple) else [node.slice]
    return []


def spells_out_motion_tools(module: Module) -> bool:
    for node in ast.walk(module.tree):
        elements = _elements(node)
        named = {_motion_tool_named(e) for e in elements}
        if set(MOTION_TOOL_NAMES) <= named and not any(_other_tool_named(e) for e in elements):
            return True
    return False


def motion_tool_comparisons(module: Module) -> list[int]:
    lines = []
    for node in ast.walk(module.tree):
        if not isinstance(node, ast.Compare):
            continue
        if not any(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn)) for op in node.ops):
            continue
        for side in (node.left, *node.comparators):
            if _motion_tool_named(side) or any(_motion_tool_named(e) for e in _elements(side)):
                lines.append(node.lineno)
                break
    return lines


def layer_violations(modules: dict[str, Module], graph: dict[str, set[str]]) -> list[str]:
    out = []
    for name, deps in sorted(graph.items()):
        for dep in sorted(deps):
            low = name.startswith(("ctm_mcp.robot", "ctm_mcp.ctm", "ctm_mcp.schemas"))
            if low and dep.startswith(("ctm_mcp.server", "ctm_mcp.evaluation")):
                out.append(f"{name} imports {dep}")
            if name.startswith("ctm_mcp.schemas") and dep.startswith(("ctm_mcp.robot", "ctm_mcp.ctm")):
                out.append(f"{name} imports {dep}")
            if (name.startswith("ctm_mcp.ctm") and not name.startswith("ctm_mcp.ctm.training")
                    and dep.startswith("ctm_mcp.robot")):
                out.append(f"{name} imports {dep}")
            if name.startswith("ctm_mcp.robot") and dep.startswith("ctm_mcp.ctm"):
                out.append(f"{name} imports {dep}")
    return out


def figures(root: Path = ROOT) -> Figures:
    modules = load_modules(root)
    known = set(modules)
    graph = {name: imports(m, known) for name, m in modules.items()}
    f = Figures()
    f.circles = circles(graph)
    longest = max(modules.values(), key=lambda m: m.lines)
    f.longest = (longest.name, longest.lines)
    for name, m in sorted(modules.items()):
        if spells_out_motion_tools(m):
            f.files_naming_motion_tools.append(name)
        if not name.startswith(REGISTRY_PREFIXES):
            f.motion_tool_comparisons += [f"{name}:{line}" for line in sorted(motion_tool_comparisons(m))]
    f.layer_violations = layer_violations(modules, graph)
    return f


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--root", type=Path, default=ROOT, help="the checkout to read (default: this one)")
    args = p.parse_args(argv)
    f = figures(args.root)
    if args.json:
        print(json.dumps(f.as_dict(), indent=2))
        return 0
    print(f"import circles among ctm_mcp modules: {len(f.circles)}")
    for group in f.circles:
        print(f"  {' <-> '.join(group)}")
    print(f"longest module: {f.longest[0]} ({f.longest[1]} lines)")
    print(f"files that spell out the motion-tool list: {len(f.files_naming_motion_tools)}")
    for name in f.files_naming_motion_tools:
        print(f"  {name}")
    print(f"comparisons on a motion tool's name outside the registry: {len(f.motion_tool_comparisons)}")
    for where in f.motion_tool_comparisons:
        print(f"  {where}")
    print(f"layer rule violations: {len(f.layer_violations)}")
    for v in f.layer_violations:
        print(f"  {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
