"""Which planner kernels run by default: the ahead-of-time build once it is in the cache; before that (or
when it cannot be built) the numba JIT, with one log line, and the build started for next time."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.planner.search import aot

REPO_ROOT = Path(__file__).resolve().parents[1]
EDGES = "# n=4 m=4 k=3\n1,2,1,5,0\n2,4,1,5,0\n1,3,2,0,1\n3,4,2,0,1\n"


def run_pareto(tmp_path: Path, cache: Path) -> subprocess.CompletedProcess[str]:
    edges = tmp_path / "edges.csv"
    edges.write_text(EDGES)
    # MOPP_NATIVE=0: these are the numpy kernels' choices (the numpy-free kernel: tests/test_pareto_native.py)
    env = dict(os.environ, MOPP_CACHE_DIR=str(cache), PYTHONPATH=str(REPO_ROOT), MOPP_NATIVE="0")
    env.pop("MOPP_KERNELS", None)
    return subprocess.run([sys.executable, "-m", "mopp.cli", "pareto", "--edges", str(edges), "--start", "1",
                           "--goal", "4", "--json"], capture_output=True, text=True, env=env, cwd=REPO_ROOT,
                          timeout=300, check=False)


def build_folder_in(cache: Path) -> Path:
    return cache / "planner-kernels" / aot.stamp()


def stop_build(folder: Path) -> None:
    """End the background build this test started (by its process id, read from the lock file)."""
    try:
        pid = int((folder / aot.LOCK).read_text())
    except (OSError, ValueError):
        return
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass


def test_first_use_answers_on_the_jit_and_starts_the_build(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    done = run_pareto(tmp_path, cache)
    folder = build_folder_in(cache)
    try:
        assert done.returncode == 0, done.stderr
        assert [p["cost"] for p in json.loads(done.stdout)["paths"]] == [[2, 10, 0], [4, 0, 2]]
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "planner kernels:" in lines[0] and "background" in lines[0], done.stderr
        assert "using the numba JIT kernels" in lines[0]
        assert (folder / aot.LOCK).exists() or (folder / aot.INDEX).exists()
        again = run_pareto(tmp_path, cache)  # while the build runs: no second build, still one line
        assert again.returncode == 0 and "under way" in again.stderr or (folder / aot.INDEX).exists()
    finally:
        stop_build(folder)


def test_a_failed_build_is_said_once_per_run_and_not_retried(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    folder = build_folder_in(cache)
    folder.mkdir(parents=True)
    (folder / aot.FAILED).write_text("failed\n")
    done = run_pareto(tmp_path, cache)
    assert done.returncode == 0
    assert [p["cost"] for p in json.loads(done.stdout)["paths"]] == [[2, 10, 0], [4, 0, 2]]
    (line,) = done.stderr.strip().splitlines()
    assert "the ahead-of-time build failed" in line and str(folder) in line
    assert not (folder / aot.LOCK).exists()


def test_an_unwritable_cache_falls_back_with_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    done = run_pareto(tmp_path, blocker)
    assert done.returncode == 0
    (line,) = done.stderr.strip().splitlines()
    assert "cannot build ahead of time" in line


def test_a_build_of_other_sources_is_not_loaded(tmp_path: Path) -> None:
    (tmp_path / aot.INDEX).write_text('{"stamp": "not-these-sources", "kernels": {}}')
    (tmp_path / f"{aot.MODULE}.cpython-311-x86_64-linux-gnu.so").write_text("")
    assert aot.load(tmp_path) is None
    (tmp_path / aot.INDEX).write_text("not json")
    assert aot.load(tmp_path) is None


def kernels_chosen(cache: Path, code: str, **env: str) -> str:
    """Which kernels ``default()`` picks in a fresh process that first runs ``code``, with planner cache ``cache``."""
    script = f"{code}\nfrom services.planner.search import kernelset\nprint(kernelset.describe(kernelset.default()))"
    environment = {k: v for k, v in os.environ.items() if k != "MOPP_KERNELS"}
    environment.update(PYTHONPATH=str(REPO_ROOT), MOPP_CACHE_DIR=str(cache), **env)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=environment,
                          cwd=REPO_ROOT, timeout=300, check=True)
    return done.stdout.strip()


@pytest.mark.slow
def test_a_fresh_process_loads_the_build_and_one_with_numba_keeps_the_jit(aot_kernel_cache: Path) -> None:
    # aot_kernel_cache (tests/conftest.py): the build of every kernel, made once for the session
    assert (build_folder_in(aot_kernel_cache) / aot.INDEX).exists()
    assert kernels_chosen(aot_kernel_cache, "pass") == "ahead-of-time"
    assert kernels_chosen(aot_kernel_cache, "import numba") == "jit"
    assert kernels_chosen(aot_kernel_cache, "pass", MOPP_KERNELS="jit") == "jit"
