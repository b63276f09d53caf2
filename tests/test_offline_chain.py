"""The offline chain: ``mopp slam --out`` writes an ``edges.csv`` that ``mopp pareto --edges`` plans on.

Both are run as the real commands (separate processes), on the KITTI 06 clip in ../shared (skipped when it
is absent). Issue 14 item 5: the planner used to refuse the SLAM file's ``kind,a,b,distance`` header.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.conftest import require_shared


def mopp(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mopp.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, check=False)


def test_mopp_slam_output_feeds_mopp_pareto(tmp_path: Path) -> None:
    kitti = require_shared("data", "kitti-mini", "sequences", "06").parents[1]
    out = tmp_path / "slam"
    slam = mopp("slam", "--kitti", str(kitti), "--sequence", "06", "--out", str(out), "--end", "30",
                "--no-loop-closing", "--no-progress")
    assert slam.returncode == 0, slam.stderr
    rows = [line.split(",") for line in (out / "edges.csv").read_text().splitlines()[1:]]
    assert rows and all(kind == "odometry" for kind, *_ in rows)
    last = int(rows[-1][2])

    plan = mopp("pareto", "--edges", str(out / "edges.csv"), "--start", "0", "--goal", str(last), "--json")
    assert plan.returncode == 0, plan.stderr
    paths = json.loads(plan.stdout)["paths"]
    # Without loop edges the keyframes form a chain: one path through all of them, the travelled distance.
    assert [p["nodes"] for p in paths] == [list(range(last + 1))]
    assert paths[0]["cost"][0] == sum(float(distance) for *_, distance in rows)

    table = mopp("pareto", "--edges", str(out / "edges.csv"), "--start", "0", "--goal", str(last),
                 "--objectives", "distance")
    assert table.returncode == 0 and table.stdout.split()[:4] == ["#", "distance", "hops", "path"]
