"""The ahead-of-time build of the planner kernels in the user's cache: where it lives, loading it, starting it.

Why a build at all: a numba JIT kernel, even loaded from numba's disk cache, costs a fresh process about
0.3 s to import numba (it imports scipy.linalg and numpy.f2py) plus about 0.3 s to start numba's code
generator on the first call, several times what a one-shot ``mopp pareto`` searches. The same kernels
compiled ahead of time are a plain CPython extension that needs only numpy.

Where: ``$MOPP_CACHE_DIR`` (default ``$XDG_CACHE_HOME/mopp``, else ``~/.cache/mopp``), in
``planner-kernels/<stamp>/``. The stamp hashes the kernel sources, the Python, numpy and numba versions and
the CPU model the build is compiled for, so a change to any of them makes a new folder, and a stale build is
never loaded.

When: on first use. :func:`ensure_built` starts ``python -m services.planner.search.aot_build`` in the
background (its own session, its output in ``build.log`` beside the build); the process that asked runs on
the JIT kernels, later ones load the build. A lock file keeps to one build at a time, and a failed build
leaves ``failed`` so it is not retried on every run (delete the folder to retry). To build up front, e.g.
at install: ``python -m services.planner.search.aot_build``.

This module imports nothing of the kernels or of numba: loading must stay cheap.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import os
import sys
import time
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np

__all__ = ["MODULE", "build_folder", "cache_root", "ensure_built", "load", "stamp"]

MODULE = "_pareto_aot"
INDEX = f"{MODULE}.json"
LOCK, FAILED, LOG = "building.lock", "failed", "build.log"
_HERE = Path(__file__).resolve().parent
_SOURCES = ("kernels.py", "abi.py", "heap.py")
_STALE_LOCK_S = 30 * 60  # a build takes about a minute; a lock this old belongs to a build that died


def stamp() -> str:
    """Hash of what the build depends on: the kernel sources, the Python, numpy and numba versions, the CPU.

    CRC-32 and Adler-32 (64 bits together) from zlib, not hashlib: importing hashlib loads OpenSSL, a
    noticeable part of a one-shot command's start, and a cache key needs no cryptographic strength.
    """
    material = b"".join((_HERE / name).read_bytes() for name in _SOURCES)
    material += f"|{sys.version}|{np.__version__}|{_numba_version()}|{_cpu()}".encode()
    return f"{zlib.crc32(material):08x}{zlib.adler32(material):08x}"


def _numba_version() -> str:
    """numba's version without importing it (0.3 s) or importlib.metadata (40 ms): its _version.py."""
    spec = importlib.util.find_spec("numba")
    if spec is None or spec.origin is None:
        return "none"
    try:
        return (Path(spec.origin).parent / "_version.py").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return "unknown"


def _cpu() -> str:
    """This machine's CPU model and instruction-set flags (the build is compiled for them), read cheaply."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            head = info.read(8192)
    except OSError:
        import platform  # elsewhere than Linux

        return f"{platform.machine()}|{platform.processor()}"
    wanted = ("model name", "flags", "cpu family", "model\t")
    return "|".join(line for line in head.splitlines() if line.startswith(wanted))


def cache_root() -> Path:
    """The folder that holds every build (one subfolder per stamp)."""
    base = os.environ.get("MOPP_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mopp"
    return Path(base) / "planner-kernels"


def build_folder() -> Path:
    """Where the build for these sources and versions lives."""
    return cache_root() / stamp()


def load(directory: Path | None = None) -> SimpleNamespace | None:
    """The ahead-of-time kernels (same names and behaviour as the JIT ones), or None if absent or stale."""
    directory = build_folder() if directory is None else directory
    try:
        index = json.loads((directory / INDEX).read_text())
    except (OSError, ValueError):
        return None
    suffixes = importlib.machinery.EXTENSION_SUFFIXES
    extension = next((p for p in directory.glob(f"{MODULE}.*") if any(p.name.endswith(s) for s in suffixes)), None)
    if not isinstance(index, dict) or index.get("stamp") != stamp() or extension is None:
        return None
    spec = importlib.util.spec_from_file_location(MODULE, extension)
    try:
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        kernels = {}
        for name, exports in index["kernels"].items():
            table = [(tuple(types), getattr(module, export)) for export, types in exports]
            kernels[name] = table[0][1] if len(table) == 1 else _by_array_dtypes(table)
    except (ImportError, AttributeError, KeyError, TypeError, ValueError):
        return None
    return SimpleNamespace(**kernels, ahead_of_time=True)


def _by_array_dtypes(table: list[tuple[tuple[str | None, ...], object]]):  # noqa: ANN202 - a kernel
    """One callable over several exported signatures, picked by the dtypes of the array arguments.

    Only the arguments whose dtype tells the signatures apart are looked at (for the staircase kernel: the
    type of objective 1), so the choice costs next to nothing per call.
    """
    telling = [i for i in range(len(table[0][0])) if len({types[i] for types, _ in table}) > 1]
    by_dtypes = {tuple(types[i] for i in telling): function for types, function in table}

    def call(*args: object) -> object:
        key = tuple(str(getattr(args[i], "dtype", None)) for i in telling)
        function = by_dtypes.get(key)
        if function is None:
            raise TypeError(f"no ahead-of-time signature for argument dtypes {key} at positions {telling}")
        return function(*args)

    return call


def ensure_built(directory: Path | None = None) -> str:
    """Start the build in the background unless it is running or failed; says what happened, in a sentence."""
    directory = build_folder() if directory is None else directory
    if (directory / FAILED).exists():
        return f"the ahead-of-time build failed (see {directory / LOG}; delete {directory} to retry)"
    lock = directory / LOCK
    try:
        directory.mkdir(parents=True, exist_ok=True)
        if lock.exists() and time.time() - lock.stat().st_mtime > _STALE_LOCK_S:
            lock.unlink(missing_ok=True)
        descriptor = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return f"the ahead-of-time build is under way in {directory}"
    except OSError as exc:
        return f"cannot build ahead of time into {directory} ({exc.strerror or exc})"
    try:
        pid = _start_build(directory)
        os.write(descriptor, str(pid).encode())  # the build's process id, which is its session's too
    except OSError as exc:
        lock.unlink(missing_ok=True)
        return f"cannot start the ahead-of-time build ({exc.strerror or exc})"
    finally:
        os.close(descriptor)
    return f"building them ahead of time into {directory} in the background (about a minute)"


def _start_build(directory: Path) -> int:
    """Run the build detached (own session, output in the log) so this process neither waits nor kills it."""
    import subprocess  # here: loading a build, the common case, needs no subprocess machinery

    root = str(_HERE.parents[2])  # the folder holding the services package: the child imports these sources
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
    with open(directory / LOG, "wb") as log:
        command = [sys.executable, "-m", "services.planner.search.aot_build", "--into", str(directory),
                   "--lock", str(directory / LOCK)]
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                cwd=root, start_new_session=True).pid
