"""Fixtures shared by the whole suite: where ../shared lives, free ports, a real MOPP stack."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from mopp.testing import free_port

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_root() -> Path | None:
    """The ../shared folder (facts and KITTI data for tests), or None when it is absent."""
    candidate = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    return candidate if candidate.is_dir() else None


def require_shared(*parts: str) -> Path:
    """Path inside ../shared, or skip the test with the reason when it is missing."""
    root = shared_data_root()
    if root is None:
        pytest.skip("../shared is absent (set MOPP_SHARED to its location)")
    path = root.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent")
    return path


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def make_stack(tmp_path, endpoint):
    """Factory: ``make_stack(["router", "planner"])`` starts a real stack, torn down after the test."""
    from mopp.testing import Stack

    stacks = []

    def make(services, **kwargs):
        stack = Stack(list(services), endpoint, tmp_path / "logs", **kwargs)
        stacks.append(stack)
        stack.start()
        return stack

    yield make
    for stack in stacks:
        stack.stop()


@pytest.fixture(scope="session", autouse=True)
def compiled_planner_core():
    """Compile the numba search core once (its cache then serves every planner process the tests start).

    On a fresh clone the first compilation takes tens of seconds; paying it here keeps it out of the
    start-up deadlines of the integration tests.
    """
    from services.planner.search.compiled import warm_up

    warm_up()


@pytest.fixture(scope="session")
def aot_kernel_cache(tmp_path_factory) -> Path:
    """A planner cache (``MOPP_CACHE_DIR``) holding the ahead-of-time kernel build for these sources, built once
    for the session: it compiles every kernel (a minute or two here), and two test files load it."""
    from services.planner.search import aot, aot_build

    cache = tmp_path_factory.mktemp("aot-cache")
    aot_build.build_into(cache / "planner-kernels" / aot.stamp())
    return cache
