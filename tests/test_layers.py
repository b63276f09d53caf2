"""The layer rule: imports point down only, and every module imports.

Layers, bottom to top (docs/architecture.md):

1. ``shared``: the bus contract (keys, messages, file formats) and the runtime every service runs on.
2. ``services.<name>``: one package per service (slam, detector, planner, replay): its pure algorithms
   and its thin service. A service imports ``shared`` and itself, never another service: what they
   exchange goes through the bus contract in ``shared``.
3. ``mopp``: the tools and the ``mopp`` command (CLI dispatch, synthetic town, demo, test stack).

``bench/`` and ``tests/`` may import anything; nothing in the product imports them.

The check reads every ``import`` statement of every module with :mod:`ast`, the ones inside functions
included (lazy imports are where an upward import would hide), then imports every module for real.
Run it alone with ``pytest tests/test_layers.py``.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("shared", "services", "mopp")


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


def violations_of(module: str, path: Path) -> list[str]:
    level, unit = layer(module)
    problems = []
    for line, target in imported_names(path, module):
        target_level, target_unit = layer(target)
        if target_level < 0 or target == "services":
            continue
        upward = target_level > level
        sideways = level == 1 and target_level == 1 and target_unit != unit
        if upward or sideways:
            rule = "imports a layer above it" if upward else "imports another service (go through shared)"
            shown = path.relative_to(REPO_ROOT) if path.is_relative_to(REPO_ROOT) else path
            problems.append(f"{shown}:{line}: {module} {rule}: {target}")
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


def test_bench_scripts_import_without_sys_path_edits() -> None:
    for path in sorted((REPO_ROOT / "bench").glob("*.py")):
        assert "sys.path.insert" not in path.read_text(), path
    importlib.import_module("bench.compare_planner")
