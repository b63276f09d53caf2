"""``mopp pareto`` (mopp.pareto_cli.main) on small edge files written by the tests."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mopp.pareto_cli import main
from services.planner.search.costgraph import EdgeFileError, read_edges_csv

DIAMOND = """# n=5 m=5 k=3
1,2,1,5,0
2,4,1,5,0
1,3,2,0,1
3,4,2,0,1
1,4,9,9,9
"""


@pytest.fixture
def edges_file(tmp_path: Path) -> Path:
    path = tmp_path / "edges.csv"
    path.write_text(DIAMOND)
    return path


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_json_output(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "4", "--json")
    assert out["paths"] == [{"nodes": [1, 2, 4], "cost": [2, 10, 0]}, {"nodes": [1, 3, 4], "cost": [4, 0, 2]}]
    assert out["complete"] is True and out["reason"] is None and out["elapsed_s"] >= 0


def test_table_output(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--edges", str(edges_file), "--start", "1", "--goal", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["#", "c1", "c2", "c3", "hops", "path"]
    assert lines[1].split() == ["1", "2", "10", "0", "2", "1", "2", "4"]
    assert lines[2].split() == ["2", "4", "0", "2", "2", "1", "3", "4"]
    assert "2 Pareto-optimal path(s), complete" in lines[3]


@pytest.mark.parametrize("spec", ["1,3", "c1,c3", "C1, c3"])
def test_objective_subset(edges_file: Path, capsys: pytest.CaptureFixture[str], spec: str) -> None:
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "4", "--objectives", spec,
                   "--json")
    # Without cars, the c1-shortest path (which has no trucks) dominates the others.
    assert out["paths"] == [{"nodes": [1, 2, 4], "cost": [2, 0]}]


def test_objective_order_is_respected(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "4", "--objectives", "2,1",
                   "--json")
    assert [p["cost"] for p in out["paths"]] == [[0, 4], [10, 2]]


def test_directed_and_unreachable(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--edges", str(edges_file), "--start", "4", "--goal", "1", "--directed", "--json")
    assert out["paths"] == [] and out["complete"] is True and out["reason"] == "goal unreachable from start"
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "5", "--json")
    assert out["reason"] == "goal unreachable from start"  # node 5 is declared by the header, isolated


def test_max_paths_and_all_paths(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "4", "--max-paths", "1",
                   "--json")
    assert len(out["paths"]) == 1 and out["complete"] is False and "max_paths" in out["reason"]
    out = run_json(capsys, "--edges", str(edges_file), "--start", "1", "--goal", "4", "--objectives", "1",
                   "--all-paths", "--backend", "python", "--json")
    assert out["paths"] == [{"nodes": [1, 2, 4], "cost": [2]}]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--start", "1", "--goal", "99"], "goal node 99 is not in the graph"),
        (["--start", "1", "--goal", "4", "--objectives", "c4"], "out of range"),
        (["--start", "1", "--goal", "4", "--objectives", "cars"], "neither an index"),
        (["--start", "1", "--goal", "4", "--objectives", "1,1"], "twice"),
        (["--start", "1", "--goal", "4", "--max-paths", "0"], "--max-paths"),
        (["--start", "one", "--goal", "4"], "node ids must be integers"),
    ],
)
def test_bad_input_exits_2(edges_file: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                           message: str) -> None:
    assert main(["--edges", str(edges_file), *argv]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


def test_missing_and_malformed_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--edges", str(tmp_path / "none.csv"), "--start", "1", "--goal", "2"]) == 2
    assert "edge file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("# comment\n1,2,3,4\n2,3,x,1\n")
    assert main(["--edges", str(bad), "--start", "1", "--goal", "3"]) == 2
    assert "bad.csv:3" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "where"),
    [
        ("1,2,3\n1,2\n", ":2: expected 3 columns"),
        ("1,2,-1\n", ":1: row: costs must be finite and non-negative"),
        ("a,2,1\n", ":1: node ids must be integers"),
        ("# n=2 m=2 k=1\n1,2,1\n", "header says m=2"),
        ("# n=2 m=1 k=1\n1,3,1\n", "outside 1..2"),
    ],
)
def test_reader_errors_name_the_line(tmp_path: Path, text: str, where: str) -> None:
    path = tmp_path / "e.csv"
    path.write_text(text)
    with pytest.raises(EdgeFileError, match=where):
        read_edges_csv(path)


# --- one edges format for `mopp slam --out` and `mopp pareto --edges` (issue 14, items 5 and 9) ---------

SLAM_EDGES = "kind,a,b,distance\nodometry,0,1,1.500000\nodometry,1,2,2.000000\nloop,0,2,3.000000\n"


def test_reads_the_edges_csv_that_mopp_slam_writes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "edges.csv"
    path.write_text(SLAM_EDGES)
    out = run_json(capsys, "--edges", str(path), "--start", "0", "--goal", "2", "--json")
    assert out["paths"] == [{"nodes": [0, 2], "cost": [3]}]  # the loop edge is shorter than 1.5 + 2
    assert main(["--edges", str(path), "--start", "0", "--goal", "2", "--objectives", "distance"]) == 0
    assert capsys.readouterr().out.splitlines()[0].split() == ["#", "distance", "hops", "path"]


def test_kind_column_needs_the_header(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "edges.csv"
    path.write_text("a,b,distance\n0,1,1.0\nloop,1,2,1.0\n")  # header without kind: every row u,v,cost
    assert main(["--edges", str(path), "--start", "0", "--goal", "2"]) == 2
    assert "edges.csv:3: expected 3 columns" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1,2,1e308,1\n2,3,1e308,1\n", "costs too large: the sum of objective c1 over all edges overflows"),
        ("1,2,1,1e308\n2,3,1,1e308\n", "sum of objective c2"),
        ("1,12345678901234567890,1\n", "node id 12345678901234567890 does not fit in a signed 64-bit integer"),
        ("1,1_0,1\n", "node ids must be integers"),
    ],
)
def test_bad_values_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                        message: str) -> None:
    path = tmp_path / "edges.csv"
    path.write_text(text)
    assert main(["--edges", str(path), "--start", "1", "--goal", "3"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_unreadable_edge_files_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    latin1 = tmp_path / "latin1.csv"
    latin1.write_bytes("# Straße\n1,2,1\n".encode("latin-1"))
    for path, message in [(latin1, "latin1.csv: not UTF-8 text (byte 0xdf"),
                          (tmp_path, "cannot read the edge file")]:
        assert main(["--edges", str(path), "--start", "1", "--goal", "2"]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_start_id_too_large_is_a_usage_error(edges_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--edges", str(edges_file), "--start", "12345678901234567890", "--goal", "4"]) == 2
    assert "does not fit in a signed 64-bit integer" in capsys.readouterr().err
