"""Ahead-of-time build of the planner kernels, for one-shot commands such as ``mopp pareto``.

Why: a numba JIT kernel, even loaded from its disk cache, costs a one-shot process about 0.3 s to import
numba (it imports scipy.linalg and numpy.f2py) plus about 0.3 s to start numba's code generator on the
first call: several times the 0.08 s that the largest road40 query searches. A module compiled ahead of
time with ``numba.pycc`` is a plain CPython extension that needs only numpy at run time.

Build (about a minute; rebuild after changing the kernels, a stale build is ignored)::

    python -m services.planner.search.aot

It writes ``_pareto_aot.<platform>.so`` and ``_pareto_aot.json`` next to this file (neither is in git).
The build exports every signature the JIT kernels are compiled for by
:func:`services.planner.search.compiled.warm_up`, so both paths run the same code.

Who uses it: :func:`services.planner.search.compiled.prefer_ahead_of_time` (called by ``mopp pareto``). The
planner service keeps the JIT kernels: it is long-lived, pays the start-up once, and runs searches in a
worker thread, which needs the JIT kernels' ``nogil``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

__all__ = ["MODULE", "build", "load", "stamp"]

MODULE = "_pareto_aot"
_HERE = Path(__file__).resolve().parent
_INDEX = _HERE / f"{MODULE}.json"
_SOURCES = ("kernels.py", "abi.py")


def stamp() -> str:
    """Hash of the kernel sources: a build made from other sources is stale."""
    digest = hashlib.sha256()
    for name in _SOURCES:
        digest.update((_HERE / name).read_bytes())
    return digest.hexdigest()[:16]


def load(directory: Path = _HERE) -> SimpleNamespace | None:
    """The ahead-of-time kernels (same names and behaviour as the JIT ones), or None if absent or stale."""
    try:
        index = json.loads((directory / _INDEX.name).read_text())
    except (OSError, ValueError):
        return None
    extension = next(iter(directory.glob(f"{MODULE}.*.so")), None)
    if index.get("stamp") != stamp() or extension is None:
        return None
    spec = importlib.util.spec_from_file_location(MODULE, extension)
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    except ImportError:
        return None
    kernels = {}
    for name, exports in index["kernels"].items():
        table = [(tuple(types), getattr(module, export)) for export, types in exports]
        kernels[name] = table[0][1] if len(table) == 1 else _by_array_dtypes(table)
    return SimpleNamespace(**kernels, ahead_of_time=True)


def _by_array_dtypes(table: list[tuple[tuple[str | None, ...], object]]):  # noqa: ANN202 - a kernel
    """One callable over several exported signatures, picked by the dtypes of the array arguments."""

    def call(*args: object) -> object:
        dtypes = tuple(str(a.dtype) if hasattr(a, "dtype") and hasattr(a, "shape") else None for a in args)
        for types, function in table:
            if all(t is None or t == d for t, d in zip(types, dtypes, strict=True)):
                return function(*args)
        raise TypeError(f"no ahead-of-time signature for argument dtypes {dtypes}")

    return call


def build(out_dir: Path = _HERE) -> Path:
    """Compile the kernels ahead of time into ``out_dir``; returns the extension's path."""
    from numba import types as nb_types
    from numba.pycc import CC

    from services.planner.search import kernels
    from services.planner.search.compiled import warm_up

    warm_up()  # compiles (or loads) every signature the searches use
    cc = CC(MODULE)
    cc.output_dir = str(out_dir)
    cc.verbose = False
    index: dict[str, list[tuple[str, list[str | None]]]] = {}
    for name in kernels.KERNELS:
        dispatcher = getattr(kernels, name)
        for number, signature in enumerate(dispatcher.nopython_signatures):
            export = f"{name}_{number}"
            cc.export(export, signature)(dispatcher.py_func)
            dtypes = [str(t.dtype) if isinstance(t, nb_types.Array) else None for t in signature.args]
            index.setdefault(name, []).append((export, dtypes))
    cc.compile()
    (out_dir / _INDEX.name).write_text(json.dumps({"stamp": stamp(), "kernels": index}, indent=1))
    (path,) = out_dir.glob(f"{MODULE}.*.so")
    return path


def main() -> int:
    started = time.perf_counter()
    path = build()
    print(f"built {path} in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
