"""The layer rule: imports point down only, and every module imports.

Layers, bottom to top (docs/architecture.md):

1. ``shared``: the bus contract (keys, messages, file formats) and the runtime every service runs on.
2. ``services.<name>``: one package per service (slam, detector, planner, replay): its pure algorithms
   and its thin service. A service imports ``shared`` and itself, never another service: what they
   exchange goes through the bus contract in ``shared``.
3. ``mopp``: the tools and the ``mopp`` command (CLI dispatch, synthetic town, demo, test stack).

``bench/`` and ``tests/`` may import anything; nothing in the product imports them, and ``bench/`` does
not import ``tests/`` (what both need lives in ``mopp/testing.py`` or a bench helper).

The check reads every ``import`` statement of every module with :mod:`ast`, the ones inside functions and
under ``TYPE_CHECKING`` included (lazy imports are where an upward import would hide), then imports every
module for real. It also fails on:

- a string that names a module of a higher layer (``"services.slam"`` inside ``shared/``: a module run or
  imported by name is a dependency the import statements do not show);
- a tool library (matplotlib, aiohttp, foxglove) imported below the tools (``shared/``, ``services/``);
- any import circle between the product's modules (every import counts: a circle through a lazy or a
  type-only import is still two modules that cannot be understood, or moved, one without the other).

Run it alone with ``pytest tests/test_layers.py``.
"""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("shared", "services", "mopp")
TOOL_LIBRARIES = ("matplotlib", "aiohttp", "foxglove")  # plotting, web and viewer libraries: tools only
DOTTED = re.compile(r"(shared|services|mopp)(\.[A-Za-z_][A-Za-z0-9_]*)+")  # with a dot: "mopp" alone is a namespace


def product_modules() -> list[str]:
    """Dotted names of every module of the product packages."""
    names = []
    for package in PRODUCT:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            parts = path.relative_to(REPO_ROOT).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def layer(module: str) -> tuple[int, str]:
    """``(level, unit)``: shared is 0, a service 1 (its unit is ``services.<name>``), mopp 2."""
    parts = module.split(".")
    if parts[0] == "shared":
        return 0, "shared"
    if parts[0] == "services":
        return 1, ".".join(parts[:2])
    if parts[0] == "mopp":
        return 2, "mopp"
    if parts[0] in ("tests", "bench"):
        return 3, parts[0]
    return -1, parts[0]  # third-party or standard library


def imported_names(path: Path, module: str) -> list[tuple[int, str]]:
    """``(line, module)`` of every import in the file, relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found.append((node.lineno, base))
            # "from services import planner" names a service package, not just "services"
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names if base == "services"]
    return found


def named_modules(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every string constant that is the dotted name of a product module or package."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and DOTTED.fullmatch(node.value)
            and is_product_module(node.value)]


def is_product_module(name: str) -> bool:
    base = REPO_ROOT.joinpath(*name.split("."))
    return (base / "__init__.py").exists() or base.with_suffix(".py").exists()


def crosses(level: int, unit: str, target: str) -> str | None:
    """Which rule an import of ``target`` from a module at ``(level, unit)`` breaks, or None."""
    target_level, target_unit = layer(target)
    if target_level < 0 or target == "services":
        return None
    if target_level > level:
        return "a layer above it"
    if level == 1 and target_level == 1 and target_unit != unit:
        return "another service (go through shared)"
    return None


def violations_of(module: str, path: Path) -> list[str]:
    level, unit = layer(module)
    shown = path.relative_to(REPO_ROOT) if path.is_relative_to(REPO_ROOT) else path
    problems = []
    for line, target in imported_names(path, module):
        rule = crosses(level, unit, target)
        if rule:
            problems.append(f"{shown}:{line}: {module} imports {rule}: {target}")
        if level < 2 and target.split(".")[0] in TOOL_LIBRARIES:
            problems.append(f"{shown}:{line}: {module} imports the tool library {target} (tools live in mopp/)")
    for line, target in named_modules(path):
        rule = crosses(level, unit, target)
        if rule:
            problems.append(f"{shown}:{line}: {module} names a module of {rule}: {target!r}")
    return problems


def module_path(module: str) -> Path:
    base = REPO_ROOT.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


def test_imports_point_down_only() -> None:
    problems = [p for module in product_modules() for p in violations_of(module, module_path(module))]
    assert not problems, "layer rule broken:\n" + "\n".join(problems)


def test_the_check_catches_an_upward_and_a_sideways_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import numpy\n\ndef f():\n    from mopp import cli\n    from services.slam import camera\n")
    problems = violations_of("services.planner.bad", bad)
    assert len(problems) == 2 and "layer above" in problems[0] and "another service" in problems[1]


def test_the_check_catches_a_module_named_by_string_and_a_tool_library(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text('MODULES = {"slam": "services.slam", "log": "shared.log"}\nLOGGER = "mopp.bus"\n'
                   "import matplotlib.pyplot\nfrom aiohttp import web\n")
    problems = violations_of("shared.bad", bad)
    assert len(problems) == 3, problems
    assert "tool library matplotlib.pyplot" in problems[0] and "tool library aiohttp" in problems[1]
    assert "names a module of a layer above it: 'services.slam'" in problems[2]  # a logger name is no module
    assert violations_of("mopp.bad", bad) == []  # the tools may use all of it


def spelt_keys(path: Path, prefix: str = "mopp/") -> list[tuple[int, str]]:
    """``(line, text)`` of every string in the code (not a docstring) that starts like a key of the default
    namespace (``mopp/...``), f-string parts included."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    docstrings = {id(node.value) for node in ast.walk(tree) if isinstance(node, ast.Expr)
                  and isinstance(node.value, ast.Constant)}
    return [(node.lineno, node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
            and node.value.startswith(prefix)]


def test_no_key_is_spelt_outside_the_key_module() -> None:
    """Every key comes from shared/keys.py (a ``KeySpace``), so that a second namespace reaches every module."""
    hits = [f"{module_path(m).relative_to(REPO_ROOT)}:{line}: {text!r}" for m in product_modules()
            if m != "shared.keys" for line, text in spelt_keys(module_path(m))]
    assert not hits, "keys spelt by hand (use shared.keys):\n" + "\n".join(hits)


def test_the_key_check_sees_f_strings_and_skips_docstrings(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text('"""Answers ``mopp/plan``."""\nKEY = "mopp/plan"\n\ndef stats(s):\n    return f"mopp/stats/{s}"\n')
    assert spelt_keys(bad) == [(2, "mopp/plan"), (5, "mopp/stats/")]


# --- import circles ----------------------------------------------------------------------------------


def module_imports(module: str, path: Path, known: set[str]) -> set[str]:
    """The product modules ``module`` imports: ``from a import b`` is ``a.b`` when that is a module, else ``a``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names}
    return {name for name in found if name in known and name != module}


def import_graph() -> dict[str, set[str]]:
    modules = product_modules()
    known = set(modules)
    return {m: module_imports(m, module_path(m), known) for m in modules}


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One circle ``[a, b, ..., a]`` per strongly connected group of modules (Tarjan), shortest found first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            group = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.add(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(group)

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return [circle_in(graph, group) for group in groups]


def circle_in(graph: dict[str, set[str]], group: set[str]) -> list[str]:
    """A shortest circle through the first module of ``group`` (breadth-first inside the group)."""
    start = min(group)
    paths = {start: [start]}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for target in sorted(graph[node] & group):
            if target == start:
                return [*paths[node], start]
            if target not in paths:
                paths[target] = [*paths[node], target]
                queue.append(target)
    raise AssertionError(f"no circle in {group}")  # pragma: no cover - a strongly connected group has one


def test_no_import_circles() -> None:
    circles = import_circles(import_graph())
    assert not circles, "import circles:\n" + "\n".join(" -> ".join(c) for c in circles)


def test_the_circle_check_finds_every_circle_and_only_circles() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"f"}, "f": {"e"}, "g": {"d"}}
    assert import_circles(graph) == [["a", "b", "c", "a"], ["e", "f", "e"]]
    assert import_circles({"a": {"b"}, "b": set()}) == []


def test_every_module_imports() -> None:
    """Each module imports on its own, in a fresh interpreter (no import cycle, no missing name)."""
    script = ("import importlib, sys\nfailed = []\nfor name in sys.argv[1:]:\n    try:\n"
              "        importlib.import_module(name)\n    except Exception as exc:\n"
              "        failed.append(f'{name}: {type(exc).__name__}: {exc}')\nprint('\\n'.join(failed))\n"
              "sys.exit(1 if failed else 0)\n")
    modules = [m for m in product_modules() if not m.endswith("__main__")]
    done = subprocess.run([sys.executable, "-c", script, *modules], capture_output=True, text=True, cwd=REPO_ROOT,
                          timeout=300, check=False)
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize("name", ["bench", "tests"])
def test_nothing_in_the_product_imports_bench_or_tests(name: str) -> None:
    hits = [f"{module}: {target}" for module in product_modules()
            for _, target in imported_names(module_path(module), module) if target.split(".")[0] == name]
    assert not hits, hits


def test_bench_imports_nothing_from_tests() -> None:
    hits = [f"bench/{path.name}:{line}: {target}" for path in sorted((REPO_ROOT / "bench").glob("*.py"))
            for line, target in imported_names(path, f"bench.{path.stem}") if target.split(".")[0] == "tests"]
    assert not hits, hits


def test_bench_scripts_import_without_sys_path_edits() -> None:
    for path in sorted((REPO_ROOT / "bench").glob("*.py")):
        assert "sys.path.insert" not in path.read_text(), path
    importlib.import_module("bench.compare_planner")
