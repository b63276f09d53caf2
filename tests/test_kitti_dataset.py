"""shared.kitti: the KITTI odometry reader/validator on tiny layouts built here, and on kitti-mini."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.kitti import DatasetError, KittiSequence, read_calibration, read_poses_file, write_poses_file
from tests.conftest import require_shared

FX, CX, CY, BASELINE = 100.0, 20.0, 12.0, 0.5
CALIB = (
    f"P0: {FX} 0 {CX} 0 0 {FX} {CY} 0 0 0 1 0\n"
    f"P1: {FX} 0 {CX} {-FX * BASELINE} 0 {FX} {CY} 0 0 0 1 0\n"
    f"P2: {FX} 0 {CX} 0 0 {FX} {CY} 0 0 0 1 0\n"
    "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n"
)


def make_layout(root: Path, frames: int = 4, sequence: str = "03", with_poses: bool = True) -> Path:
    """A valid KITTI layout with ``frames`` tiny 40x24 stereo PNGs; returns the sequence folder."""
    seq = root / "sequences" / sequence
    rng = np.random.default_rng(0)
    for side in ("image_0", "image_1"):
        (seq / side).mkdir(parents=True)
        for i in range(frames):
            cv2.imwrite(str(seq / side / f"{i:06d}.png"), rng.integers(0, 255, (24, 40), dtype=np.uint8))
    (seq / "calib.txt").write_text(CALIB)
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(frames)))
    if with_poses:
        poses = np.tile(np.eye(4), (frames, 1, 1))
        poses[:, 2, 3] = np.arange(frames) * 1.5
        (root / "poses").mkdir()
        write_poses_file(root / "poses" / f"{sequence}.txt", poses)
    return seq


def test_valid_layout_exposes_calibration_images_times_and_poses(tmp_path: Path) -> None:
    make_layout(tmp_path, frames=4)
    seq = KittiSequence.open(tmp_path, "03")
    assert len(seq) == 4
    c = seq.calibration
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (FX, FX, CX, CY, 40, 24)
    assert c.baseline == pytest.approx(BASELINE)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2, 0.3])
    left, right = seq.read(2)
    assert left.dtype == np.uint8 and left.shape == (24, 40) and right.shape == (24, 40)
    assert seq.ground_truth is not None and seq.ground_truth.shape == (4, 4, 4)
    assert seq.ground_truth[3, 2, 3] == pytest.approx(4.5)


def test_integer_sequence_and_range_restrict_everything(tmp_path: Path) -> None:
    make_layout(tmp_path, frames=6)
    seq = KittiSequence.open(tmp_path, 3, start=2, end=5)
    assert len(seq) == 3
    assert list(seq.frame_indices) == [2, 3, 4]
    np.testing.assert_allclose(seq.timestamps, [0.2, 0.3, 0.4])
    assert seq.ground_truth[0, 2, 3] == pytest.approx(3.0)
    assert seq.image_paths(0)[0].name == "000002.png"
    with pytest.raises(IndexError):
        seq.read(3)


def test_layout_without_ground_truth_is_valid(tmp_path: Path) -> None:
    make_layout(tmp_path, with_poses=False)
    assert KittiSequence.open(tmp_path, "03").ground_truth is None


def _break(seq: Path, root: Path, case: str) -> str:
    """Damage a valid layout; returns a fragment the error message must contain."""
    if case == "no_sequence":
        shutil.rmtree(seq)
        return "missing folder .*sequences/03"
    if case == "no_image_1":
        for f in (seq / "image_1").iterdir():
            f.unlink()
        (seq / "image_1").rmdir()
        return "image_1"
    if case == "no_calib":
        (seq / "calib.txt").unlink()
        return "calib.txt"
    if case == "no_times":
        (seq / "times.txt").unlink()
        return "times.txt"
    if case == "right_missing_image":
        (seq / "image_1" / "000003.png").unlink()
        return "has 4 images but"
    if case == "right_renamed_image":
        (seq / "image_1" / "000003.png").rename(seq / "image_1" / "000009.png")
        return "000003.png"
    if case == "times_short":
        (seq / "times.txt").write_text("0\n0.1\n")
        return "2 timestamps for 4 images"
    if case == "times_garbage":
        (seq / "times.txt").write_text("0\nabc\n0.2\n0.3\n")
        return "times.txt:2"
    if case == "calib_no_p1":
        (seq / "calib.txt").write_text(CALIB.splitlines()[0] + "\n")
        return "missing line P1"
    if case == "calib_short_line":
        (seq / "calib.txt").write_text(CALIB.replace("P1: 100.0 0", "P1: 0", 1))
        return "P1 needs 12 numbers, found 11"
    if case == "calib_non_numeric":
        (seq / "calib.txt").write_text(CALIB.replace("P0: 100.0", "P0: x"))
        return "non-numeric"
    if case == "calib_no_colon":
        (seq / "calib.txt").write_text("P0 1 2 3\n" + CALIB)
        return "expected 'NAME: numbers'"
    if case == "calib_zero_baseline":
        (seq / "calib.txt").write_text(CALIB.replace(f"{-FX * BASELINE}", "0"))
        return "baseline"
    if case == "first_image_corrupt":
        (seq / "image_0" / "000000.png").write_bytes(b"not a png")
        return "000000.png"
    if case == "poses_count":
        (root / "poses" / "03.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
        return "1 poses for 4 images"
    if case == "poses_malformed":
        (root / "poses" / "03.txt").write_text("1 0 0\n" * 4)
        return "03.txt:1"
    raise AssertionError(case)


BROKEN = [
    "no_sequence", "no_image_1", "no_calib", "no_times", "right_missing_image", "right_renamed_image",
    "times_short", "times_garbage", "calib_no_p1", "calib_short_line", "calib_non_numeric", "calib_no_colon",
    "calib_zero_baseline", "first_image_corrupt", "poses_count", "poses_malformed",
]  # fmt: skip


@pytest.mark.parametrize("case", BROKEN)
def test_every_broken_layout_raises_dataset_error_naming_the_problem(tmp_path: Path, case: str) -> None:
    seq = make_layout(tmp_path)
    expected = _break(seq, tmp_path, case)
    with pytest.raises(DatasetError, match=expected):
        KittiSequence.open(tmp_path, "03")


def test_missing_root_names_the_folder(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="missing folder .*nowhere"):
        KittiSequence.open(tmp_path / "nowhere", "03")


@pytest.mark.parametrize(
    ("start", "end", "message"),
    [(4, None, "start frame 4"), (2, 2, "end frame 2"), (0, 9, "end frame 9"), (-1, None, "start frame -1")],
)
def test_invalid_range_is_rejected(tmp_path: Path, start: int, end: int | None, message: str) -> None:
    make_layout(tmp_path)
    with pytest.raises(DatasetError, match=message):
        KittiSequence.open(tmp_path, "03", start=start, end=end)


def test_unreadable_image_in_the_middle_fails_when_read(tmp_path: Path) -> None:
    seq_dir = make_layout(tmp_path)
    (seq_dir / "image_1" / "000002.png").write_bytes(b"\x89PNG truncated")
    seq = KittiSequence.open(tmp_path, "03")  # only the first image is probed at open
    seq.read(1)
    with pytest.raises(DatasetError, match=r"image_1/000002\.png"):
        seq.read(2)


def test_image_of_the_wrong_size_fails_when_read(tmp_path: Path) -> None:
    seq_dir = make_layout(tmp_path)
    cv2.imwrite(str(seq_dir / "image_0" / "000001.png"), np.zeros((10, 10), np.uint8))
    seq = KittiSequence.open(tmp_path, "03")
    with pytest.raises(DatasetError, match="is 10x10, expected 40x24"):
        seq.read(1)


def test_pose_file_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :] = rng.normal(size=(5, 3, 4))
    write_poses_file(tmp_path / "p.txt", poses)
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 5 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_poses_file(tmp_path / "p.txt"), poses, rtol=1e-8)
    write_poses_file(tmp_path / "q.txt", poses[:, :3, :])
    np.testing.assert_allclose(read_poses_file(tmp_path / "q.txt"), poses, rtol=1e-8)


def test_pose_file_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="cannot read pose file"):
        read_poses_file(tmp_path / "absent.txt")
    with pytest.raises(ValueError, match=r"shape \(N, 4, 4\)"):
        write_poses_file(tmp_path / "x.txt", np.zeros((3, 4)))


def test_read_calibration_directly(tmp_path: Path) -> None:
    (tmp_path / "calib.txt").write_text(CALIB)
    calib = read_calibration(tmp_path / "calib.txt", width=40, height=24)
    assert calib.baseline == pytest.approx(BASELINE) and calib.width == 40


def test_real_kitti_mini() -> None:
    seq = KittiSequence.open(require_shared("data", "kitti-mini"), "06")
    assert len(seq) == 51
    c = seq.calibration
    assert (c.width, c.height) == (1226, 370)
    assert c.fx == pytest.approx(707.0912) and c.baseline == pytest.approx(0.5372, abs=1e-3)
    assert seq.ground_truth is not None and seq.ground_truth.shape == (51, 4, 4)
    np.testing.assert_allclose(seq.ground_truth[0], np.eye(4), atol=1e-6)
    left, right = seq.read(50)
    assert left.shape == right.shape == (370, 1226) and left.dtype == np.uint8
    assert seq.timestamps[1] == pytest.approx(0.1044989)
