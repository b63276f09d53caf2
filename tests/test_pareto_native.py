"""The numpy-free path of ``mopp pareto`` (services/planner/search/native.py): the same Pareto sets as the
other kernels, the same rows as the careful reader, a clean fall-back, and no numpy imported."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from services.planner.search import native
from services.planner.search.costgraph import read_edge_file
from services.planner.search.pareto import pareto_paths
from shared import edgefile
from tests.conftest import require_shared

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    """The kernel, built into a cache of this test module's own (so the first build is exercised)."""
    cache = tmp_path_factory.mktemp("native-cache")
    old = os.environ.get("MOPP_CACHE_DIR")
    os.environ["MOPP_CACHE_DIR"] = str(cache)
    native._loaded.clear()
    try:
        built = native.kernel()
    finally:
        native._loaded.clear()
        if old is None:
            os.environ.pop("MOPP_CACHE_DIR", None)
        else:
            os.environ["MOPP_CACHE_DIR"] = old
    if built is None:
        pytest.skip("no C compiler here: the numpy kernels answer instead")
    return built


def random_file(path: Path, rng: random.Random, integral: bool) -> None:
    n, k = rng.randint(2, 12), rng.randint(1, 4)
    declared = integral and rng.random() < 0.5
    rows = []
    for _ in range(rng.randint(1, 30)):
        u, v = rng.randint(1, n), rng.randint(1, n)
        costs = [rng.randint(0, 6) if integral else round(rng.uniform(0, 3), rng.choice((1, 3))) for _ in range(k)]
        rows.append(",".join(map(str, [u, v, *costs])))
    head = f"# n={n} m={len(rows)} k={k}\n" if declared else ""
    path.write_text(head + "\n".join(rows) + "\n")


def check_paths(result, graph, directed: bool) -> None:
    """Every path is loopless, follows edges of the file, and costs what it says (summed from the start)."""
    arcs: dict[tuple[int, int], list[tuple[float, ...]]] = {}
    for u, v, cost in graph.edges():
        arcs.setdefault((u, v), []).append(tuple(cost))
        if not directed:
            arcs.setdefault((v, u), []).append(tuple(cost))
    for path in result.paths:
        assert len(set(path.nodes)) == len(path.nodes)
        options = [[c for c in arcs[(a, b)]] for a, b in zip(path.nodes, path.nodes[1:], strict=False)]
        assert all(options), path

        def sums(prefix: tuple[float, ...], rest: list) -> set[tuple[float, ...]]:
            if not rest:
                return {prefix}
            return set().union(*(sums(tuple(x + c for x, c in zip(prefix, cost, strict=True)), rest[1:])
                                 for cost in rest[0]))
        assert path.cost in sums(tuple(0.0 for _ in path.cost), options)


@pytest.mark.parametrize("integral", [True, False])
def test_random_graphs_give_the_reference_pareto_sets(lib, tmp_path, integral):
    rng = random.Random(24 + integral)
    for case in range(60):
        path = tmp_path / f"g{case}.csv"
        random_file(path, rng, integral)
        directed = rng.random() < 0.3
        graph = read_edge_file(path, directed=directed).graph
        edges = native.read_plain(path)
        assert edges is not None
        nodes = graph.nodes()
        start, goal = rng.choice(nodes), rng.choice(nodes)
        ours = native.search_plain(lib, edges, start, goal, directed=directed)
        reference = pareto_paths(graph, start, goal, backend="python")
        assert ours is not None and ours.costs() == reference.costs(), (path.read_text(), start, goal)
        assert (ours.complete, ours.reason) == (reference.complete, reference.reason)
        check_paths(ours, graph, directed)
        if len(reference.paths) > 1:  # truncation: the first max_paths in lexicographic order, marked
            cut = native.search_plain(lib, edges, start, goal, directed=directed, max_paths=1)
            assert cut is not None and cut.costs() == reference.costs()[:1] and not cut.complete


def test_benchmark_queries_give_the_known_pareto_sizes(lib):
    """The exact Pareto-set sizes of the benchmark queries (../shared's notes, agreed by the C++ peer)."""
    expected = {("road40", 1, 1600): 1889, ("road40", 261, 1283): 529, ("grid30", 1, 900): 1271,
                ("road80", 5916, 3795): 642, ("road80", 3660, 4418): 478, ("road20", 1, 400): 103}
    for (instance, start, goal), size in expected.items():
        edges = native.read_plain(require_shared("bench", "mosp", instance, "edges.csv"))
        assert edges is not None
        result = native.search_plain(lib, edges, start, goal)
        assert result is not None and len(result.paths) == size, (instance, start, goal)
        assert result.costs() == sorted(result.costs())


def test_road20_matches_the_reference_path_for_path(lib):
    path = require_shared("bench", "mosp", "road20", "edges.csv")
    graph = read_edge_file(path).graph
    ours = native.search_plain(lib, native.read_plain(path), 390, 102)
    reference = pareto_paths(graph, 390, 102, backend="python")
    assert ours is not None and ours.costs() == reference.costs() and ours.labels_expanded == reference.labels_expanded
    check_paths(ours, graph, False)


def test_plain_rows_are_the_careful_readers_and_the_rest_is_left_to_it(tmp_path):
    plain = tmp_path / "plain.csv"
    plain.write_text("# n=5 m=3 k=2\n3,1,1.5,2\n1,2,0,1e2\n2,3,-0,4\n")
    rows, ours = edgefile.read_edge_rows(plain), native.read_plain(plain)
    assert ours is not None and list(ours.node_ids) == [1, 2, 3, 4, 5]
    assert [ours.node_ids[u] for u in ours.us] == rows.us.tolist()
    assert [ours.node_ids[v] for v in ours.vs] == rows.vs.tolist()
    assert [list(c) for c in ours.columns] == rows.costs.T.tolist()
    unheaded = tmp_path / "unheaded.csv"
    unheaded.write_text("30,10,1\n10,20,2\n")
    graph, ours = read_edge_file(unheaded).graph, native.read_plain(unheaded)
    assert ours is not None and list(ours.node_ids) == graph.node_ids.tolist() == [30, 10, 20]
    for text in ("kind,a,b,distance\nodometry,0,1,1.250000\nloop,1,2,0.500000\n", "u,v,,time\n5,6,1,2\n",
                 "# n=3 m=1 k=1\nKind , a, b ,d\nx y,3,1,2\n"):
        path = tmp_path / "headed.csv"
        path.write_text(text)
        rows, ours = edgefile.read_edge_rows(path), native.read_plain(path)
        assert ours is not None and ours.names == rows.names, text
        assert [ours.node_ids[u] for u in ours.us] == rows.us.tolist() and [list(c) for c in ours.columns] == \
            rows.costs.T.tolist()
    for text in ("kind,a,b,d\n1,2,3\n", "a,b\n1,2\n", "kind,a,b,d\nodometry, 1,2,3\n", "a,b,c\n1,2,3\n#\n",
                 "1,2,3\n# note\n2,3,4\n", "1,2,3\n\n2,3,4\n",
                 "+1,2,3\n", "1,2,-1\n", "1,2,1e999\n", "1,2,3\n1,2\n", "# n=2 m=2 k=1\n1,2,3\n", "1.0,2,3\n",
                 "# n=1 m=1 k=1\n1,2,3\n", "1,2,3 \n", "1,2,٣\n", "", "1,2\n"):
        path = tmp_path / "other.csv"
        path.write_text(text)
        assert native.read_plain(path) is None, text
    assert native.read_plain(tmp_path / "missing.csv") is None and native.read_plain("/dev/zero") is None


def run_cli(tmp_path: Path, cache: Path, *argv: str, **env: str) -> subprocess.CompletedProcess[str]:
    script = ("import json, sys\nfrom mopp.cli import main\ncode = main(sys.argv[1:])\n"
              "print(json.dumps({'numpy': 'numpy' in sys.modules, 'code': code}), file=sys.stderr)")
    environment = dict(os.environ, PYTHONPATH=str(REPO_ROOT), MOPP_CACHE_DIR=str(cache), **env)
    return subprocess.run([sys.executable, "-c", script, "pareto", *argv], capture_output=True, text=True,
                          env=environment, cwd=REPO_ROOT, timeout=120, check=False)


def test_the_command_imports_no_numpy(tmp_path, lib):
    edges = tmp_path / "edges.csv"
    edges.write_text("# n=4 m=4 k=3\n1,2,1,5,0\n2,4,1,5,0\n1,3,2,0,1\n3,4,2,0,1\n")
    done = run_cli(tmp_path, tmp_path / "cache", "--edges", str(edges), "--plan", "1:4", "--json")
    *_, last = done.stderr.strip().splitlines()
    assert json.loads(last) == {"numpy": False, "code": 0}, done.stderr
    assert [p["cost"] for p in json.loads(done.stdout)["paths"]] == [[2, 10, 0], [4, 0, 2]]


def test_no_compiler_is_said_once_and_not_retried(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MOPP_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "/bin/false")
    for attempt in range(2):
        native._loaded.clear()
        assert native.kernel() is None
        said = capsys.readouterr().err
        assert ("the native kernel did not build" in said) == (attempt == 0), said
    assert (native.build_folder() / native.FAILED).exists()
    native._loaded.clear()
    monkeypatch.setenv("MOPP_CACHE_DIR", str(tmp_path / "file"))
    (tmp_path / "file").write_text("")
    assert native.kernel() is None and "cannot build the native kernel" in capsys.readouterr().err
    native._loaded.clear()
