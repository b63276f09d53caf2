"""A package's front door without its start-up cost: names listed in ``__all__``, imported on first use.

A package ``__init__`` that imported its front-door names eagerly would load Zenoh, torch or gtsam for
anyone who imports one small module of it (``mopp pareto`` loads neither Zenoh nor torch:
docs/architecture.md). So the ``__init__`` declares where each name lives and this module's
:func:`lazy_exports` gives it a module ``__getattr__`` (PEP 562) that imports the owner on first access.

>>> getattr_, dir_ = lazy_exports("shared", {"KeySpace": "shared.keys"})
>>> getattr_("KeySpace").__name__, "KeySpace" in dir_()
('KeySpace', True)
>>> getattr_("nothing")
Traceback (most recent call last):
AttributeError: module 'shared' has no attribute 'nothing'
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable  # not typing: importing it costs a short command ~20 ms


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``, whose front-door names live in the modules ``exports`` maps
    them to; a name, once imported, is kept in the package (no second look-up)."""

    def getattr_(name: str) -> object:
        owner = exports.get(name)
        if owner is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(owner), name)
        if package in sys.modules:
            setattr(sys.modules[package], name, value)
        return value

    def dir_() -> list[str]:
        present = vars(sys.modules[package]) if package in sys.modules else {}
        return sorted(set(present) | set(exports))

    return getattr_, dir_
