"""Which build of the planner kernels a search runs: the ahead-of-time build or the numba JIT.

The choice is an argument (``kernels=`` of :func:`services.planner.search.compiled.search` and
:func:`services.planner.search.pareto.pareto_paths`), not a module setting: a caller that needs one build
says so, everyone else gets :func:`default`.

* :func:`ahead_of_time`: the kernels compiled ahead of time into the user's cache
  (:mod:`services.planner.search.aot`). A plain extension module that needs only numpy at run time, so a
  one-shot process (``mopp pareto``) skips importing numba and starting its code generator, which is
  most of such a run. Its functions hold the GIL.
* :func:`jit`: the numba JIT kernels (:mod:`services.planner.search.kernels`), loaded from numba's disk
  cache. They release the GIL, which is why the long-lived planner service asks for them explicitly: it
  runs searches in a worker thread and pays numba's start-up once.
* :func:`default`: the ahead-of-time build when a fresh one is in the cache; otherwise the JIT, with one
  log line, after starting the build in the background so the next process has it. A process that has
  loaded numba already (a service, a benchmark, the tests) gets the JIT kernels: for it they start at no
  extra cost, release the GIL, and a kernel call is about 30 us cheaper (the extension's argument
  conversion), which is 10-30 % of a sub-millisecond search. ``MOPP_KERNELS=jit`` forces the JIT
  (comparisons, or to never build).

Loading a build is memoised (a loaded extension cannot be unloaded anyway); nothing else is global.
"""

from __future__ import annotations

import functools
import os
import sys
from types import ModuleType, SimpleNamespace
from typing import TypeAlias

__all__ = ["ENVIRONMENT", "Kernels", "ahead_of_time", "default", "describe", "jit"]

# A kernel set: anything with the functions in services.planner.search.kernels.KERNELS.
Kernels: TypeAlias = ModuleType | SimpleNamespace
ENVIRONMENT = "MOPP_KERNELS"

LOGGER = "mopp.planner"


@functools.cache
def jit() -> ModuleType:
    """The numba JIT kernels (importing numba alone takes a few tenths of a second)."""
    from services.planner.search import kernels

    return kernels


@functools.cache
def ahead_of_time() -> SimpleNamespace | None:
    """The ahead-of-time kernels from the cache, or None when they are absent or stale."""
    from services.planner.search import aot

    return aot.load()


def default() -> Kernels:
    """The ahead-of-time kernels when built, else the JIT ones (and the build is started for next time);
    the JIT ones in a process that has loaded numba already, or with ``MOPP_KERNELS=jit``."""
    if "numba" in sys.modules or os.environ.get(ENVIRONMENT, "").lower() == "jit":
        return jit()
    return _built_or_jit()


@functools.cache
def _built_or_jit() -> Kernels:
    """The ahead-of-time build, or (once per process: one log line) the JIT while the build is started."""
    built = ahead_of_time()
    if built is not None:
        return built
    import logging  # here: only the fallback logs, and a one-shot command should not pay for logging

    from services.planner.search import aot

    logging.getLogger(LOGGER).warning("planner kernels: %s; using the numba JIT kernels", aot.ensure_built())
    return jit()


def describe(kernels: Kernels) -> str:
    """``"ahead-of-time"`` or ``"jit"``."""
    return "ahead-of-time" if getattr(kernels, "ahead_of_time", False) else "jit"
