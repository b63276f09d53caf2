"""Every product package has a front door: ``__all__`` names that resolve, imported only when asked for."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from tests.test_layers import module_path, product_modules

PACKAGES = [m for m in product_modules() if module_path(m).name == "__init__.py"]


def test_every_package_declares_all() -> None:
    missing = [p for p in PACKAGES if "__all__" not in module_path(p).read_text()]
    assert not missing, missing


@pytest.mark.parametrize("package", PACKAGES)
def test_every_front_door_name_resolves(package: str) -> None:
    """In a fresh interpreter, every name of ``__all__`` resolves (a name or a sub-package of the package)."""
    script = (f"import importlib\npackage = importlib.import_module({package!r})\n"
              "def found(name):\n    try:\n        return getattr(package, name)\n    except AttributeError:\n"
              "        return importlib.import_module(f'{package.__name__}.{name}')\n"
              "missing = [n for n in package.__all__ if found(n) is None]\n"
              "assert not missing, missing\n"
              "assert set(package.__all__) <= set(dir(package))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO_ROOT, timeout=300,
                          check=False)
    assert done.returncode == 0, done.stderr


def test_importing_a_front_door_loads_none_of_its_heavy_modules() -> None:
    script = ("import sys, shared, services.slam, services.detector, services.planner, mopp\n"
              "heavy = [m for m in ('zenoh', 'torch', 'gtsam', 'numba') if m in sys.modules]\n"
              "print(heavy)\nsys.exit(1 if heavy else 0)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
                          check=False)
    assert done.returncode == 0, done.stdout + done.stderr
