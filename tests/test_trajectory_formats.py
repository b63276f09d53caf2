"""``mopp slam --format tum|kitti``: the files evo reads, checked with evo itself (test-only dependency)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.slam.formats import parse_formats, tum_lines, write_tum_file
from shared.kitti import read_poses_file

evo_file_interface = pytest.importorskip("evo.tools.file_interface")
EVO_APE = Path(sys.executable).with_name("evo_ape")
EVO_TRAJ = Path(sys.executable).with_name("evo_traj")


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, (n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 50.0, (n, 3))
    return poses


def test_tum_file_reads_back_in_evo_as_the_same_poses(tmp_path: Path) -> None:
    poses, times = random_poses(25), np.arange(25) * 0.1 + 3.0
    write_tum_file(tmp_path / "t.tum", times, poses)
    trajectory = evo_file_interface.read_tum_trajectory_file(str(tmp_path / "t.tum"))
    np.testing.assert_allclose(trajectory.timestamps, times, atol=1e-6)
    np.testing.assert_allclose(np.array(trajectory.poses_se3), poses, atol=1e-7)


def test_tum_lines_reject_mismatched_input() -> None:
    with pytest.raises(ValueError, match="N timestamps"):
        tum_lines(np.zeros(3), random_poses(2))
    assert tum_lines(np.zeros(0), np.zeros((0, 4, 4))) == []


def test_parse_formats() -> None:
    assert parse_formats("tum, kitti,tum") == ("tum", "kitti")
    with pytest.raises(ValueError, match="unknown trajectory format ply"):
        parse_formats("tum,ply")


def run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mopp.cli", *argv], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def slam_run(tmp_path_factory) -> tuple[Path, Path]:
    """``mopp slam`` on the first 40 frames of the short synthetic route (front end only, seconds)."""
    root = tmp_path_factory.mktemp("synth")
    out = tmp_path_factory.mktemp("slam")
    made = run("synth", "--out", str(root), "--route", "short", "--frames", "40", "--quiet", "--workers", "1")
    assert made.returncode == 0, made.stderr
    done = run("slam", "--kitti", str(root), "--sequence", "00", "--out", str(out), "--format", "tum,kitti",
               "--no-loop-closing", "--no-progress")
    assert done.returncode == 0, done.stderr
    return root, out


@pytest.mark.skipif(not EVO_APE.exists(), reason="evo_ape is not installed beside this Python (pip install evo)")
def test_evo_ape_reads_both_formats_and_agrees(slam_run, tmp_path: Path) -> None:
    root, out = slam_run
    truth = read_poses_file(root / "poses" / "00.txt")
    times = np.loadtxt(root / "sequences" / "00" / "times.txt")
    write_tum_file(tmp_path / "truth.tum", times, truth)
    results = {}
    for fmt, reference in (("kitti", root / "poses" / "00.txt"), ("tum", tmp_path / "truth.tum")):
        zip_file = tmp_path / f"{fmt}.zip"
        done = subprocess.run([str(EVO_APE), fmt, str(reference), str(out / f"trajectory.{fmt}"), "-a",
                               "--save_results", str(zip_file), "--no_warnings"],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
        results[fmt] = evo_file_interface.load_res_file(str(zip_file)).stats["rmse"]
    # The same 40 poses through either file: the same error, and a small one (the front end on 40 frames).
    assert results["tum"] == pytest.approx(results["kitti"], rel=1e-4)
    assert 0 < results["kitti"] < 0.5, results


def test_keyframe_files_match_keyframes_txt(slam_run) -> None:
    _, out = slam_run
    rows = np.loadtxt(out / "keyframes.txt", ndmin=2)
    kitti = evo_file_interface.read_kitti_poses_file(str(out / "keyframes.kitti"))
    tum = evo_file_interface.read_tum_trajectory_file(str(out / "keyframes.tum"))
    assert len(rows) == kitti.num_poses == tum.num_poses >= 2
    np.testing.assert_allclose(np.array(kitti.poses_se3)[:, :3, :4].reshape(-1, 12), rows[:, 2:], atol=1e-6)
    np.testing.assert_allclose(np.array(tum.poses_se3), np.array(kitti.poses_se3), atol=1e-6)
    times = np.loadtxt(out / "trajectory.tum")[:, 0]
    np.testing.assert_allclose(tum.timestamps, times[rows[:, 1].astype(int)], atol=1e-6)


@pytest.mark.skipif(not EVO_TRAJ.exists(), reason="evo_traj is not installed beside this Python (pip install evo)")
def test_evo_traj_reads_the_keyframe_files(slam_run) -> None:
    _, out = slam_run
    count = len(np.loadtxt(out / "keyframes.txt", ndmin=2))
    for fmt in ("tum", "kitti"):
        done = subprocess.run([str(EVO_TRAJ), fmt, str(out / f"keyframes.{fmt}"), str(out / f"trajectory.{fmt}"),
                               "--no_warnings"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
        assert f"{count} poses" in done.stdout, done.stdout
