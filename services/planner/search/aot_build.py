"""Compile the planner kernels ahead of time (``python -m services.planner.search.aot_build``).

How: ``numba.pycc`` exports every signature that :func:`services.planner.search.compiled.warm_up`
compiles the JIT kernels for, so both builds run the same code, into a CPython extension that needs only
numpy. ``numba.pycc`` is deprecated; ``docs/planner-search.md`` ("Start-up cost") says why it is still the
way here and what happens when it goes. The build is written to a temporary folder and moved into place
only when complete, so a reader never sees half a build.

Usually started by :func:`services.planner.search.aot.ensure_built` on first use; run it by hand (at
install, in an image) to have the fast start-up from the very first command.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

from services.planner.search import aot

__all__ = ["build", "main"]


def build(out_dir: Path) -> Path:
    """Compile the kernels ahead of time into ``out_dir``; returns the extension's path."""
    import warnings

    from numba import types as nb_types

    with warnings.catch_warnings():  # the deprecation is known and handled (see the module docstring)
        warnings.simplefilter("ignore")
        from numba.pycc import CC

    from services.planner.search import kernels
    from services.planner.search.compiled import warm_up

    warm_up(kernels)  # compiles (or loads) every signature the searches use
    cc = CC(aot.MODULE)
    # This machine's CPU model, as the JIT compiles for (pycc's default is the generic x86-64 model,
    # without AVX2: about 10 % slower searches). The stamp includes the CPU, so the build is never loaded
    # on another model (a home folder shared between machines).
    cc.target_cpu = "host"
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
    (out_dir / aot.INDEX).write_text(json.dumps({"stamp": aot.stamp(), "kernels": index}, indent=1))
    (path,) = out_dir.glob(f"{aot.MODULE}.*.so")
    return path


def build_into(folder: Path) -> Path:
    """Build in a temporary folder beside ``folder``, then move the finished files into it."""
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder.parent, prefix=f".{folder.name}-") as scratch:
        built = build(Path(scratch))
        for name in (built.name, aot.INDEX):  # the index last: it is what marks the build complete
            shutil.move(str(Path(scratch) / name), str(folder / name))
    return folder / built.name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.planner.search.aot_build", description=__doc__)
    parser.add_argument("--into", type=Path, default=None, help="build folder (default: the cache's)")
    parser.add_argument("--lock", type=Path, default=None, help="lock file to remove when done")
    args = parser.parse_args(argv)
    folder = args.into or aot.build_folder()
    started = time.perf_counter()
    try:
        path = build_into(folder)
    except Exception:  # noqa: BLE001 - any failure: record it so first use does not retry on every run
        traceback.print_exc()
        (folder / aot.FAILED).write_text(f"failed at {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        print(f"ahead-of-time build failed; the planner keeps the numba JIT kernels (see {folder / aot.LOG})")
        return 1
    finally:
        if args.lock is not None:
            args.lock.unlink(missing_ok=True)
    print(f"built {path} in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
