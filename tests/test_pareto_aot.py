"""The ahead-of-time build of the planner kernels gives the same answers as the JIT kernels.

Slow (the build compiles every kernel, about a minute): ``pytest -m slow tests/test_pareto_aot.py``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner.search import aot as pareto_aot
from services.planner.search import compiled as pareto_core
from services.planner.search.costgraph import CostGraph

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def aot_kernels(aot_kernel_cache: Path):
    kernels = pareto_aot.load(aot_kernel_cache / "planner-kernels" / pareto_aot.stamp())  # (tests/conftest.py)
    assert kernels is not None and kernels.ahead_of_time
    return kernels


@st.composite
def graphs(draw: st.DrawFn) -> tuple[CostGraph, int, int]:
    n = draw(st.integers(2, 12))
    cost = st.tuples(st.floats(0, 20, allow_nan=False).map(round) if draw(st.booleans())
                     else st.floats(0, 20, allow_nan=False), st.integers(0, 4), st.integers(0, 4))
    edges = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1), cost), min_size=1, max_size=30))
    graph = CostGraph.from_edges(edges, 3, nodes=range(n))
    return graph, draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))


def run_with(kernels: object, graph: CostGraph, start: int, goal: int, **options: object) -> list:
    return pareto_core.search(graph, start, goal, kernels=kernels, **options).solutions


@settings(max_examples=60, deadline=None)
@given(case=graphs(), variant=st.sampled_from(["auto", "staircase", "generic"]), all_paths=st.booleans())
def test_same_answers_as_the_jit_kernels(aot_kernels: object, case: tuple[CostGraph, int, int], variant: str,
                                         all_paths: bool) -> None:
    graph, start, goal = case
    if start == goal or (all_paths and variant != "generic"):
        return
    from services.planner.search import kernels as pareto_kernels

    options = {"variant": variant, "all_paths": all_paths}
    assert run_with(aot_kernels, graph, start, goal, **options) == run_with(pareto_kernels, graph, start, goal,
                                                                           **options)


def test_a_stale_build_is_ignored(aot_kernels: object, tmp_path: Path) -> None:
    (tmp_path / "_pareto_aot.json").write_text('{"stamp": "not-these-sources", "kernels": {}}')
    assert pareto_aot.load(tmp_path) is None
