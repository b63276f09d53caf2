"""``mopp slam`` CLI errors: missing/truncated datasets and bad arguments exit 2 with a clear message."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mopp.slam_offline import main

CALIB = "P0: 100 0 20 0 0 100 12 0 0 0 1 0\nP1: 100 0 20 -50 0 100 12 0 0 0 1 0\n"


def make_layout(root: Path, frames: int = 4) -> Path:
    """A valid KITTI layout of tiny 40x24 random stereo PNGs (sequence 03); returns the sequence folder."""
    seq = root / "sequences" / "03"
    rng = np.random.default_rng(0)
    for side in ("image_0", "image_1"):
        (seq / side).mkdir(parents=True)
        for i in range(frames):
            cv2.imwrite(str(seq / side / f"{i:06d}.png"), rng.integers(0, 255, (24, 40), dtype=np.uint8))
    (seq / "calib.txt").write_text(CALIB)
    (seq / "times.txt").write_text("".join(f"{0.1 * i}\n" for i in range(frames)))
    return seq


def run_cli(tmp_path: Path, *extra: str, root: Path | None = None) -> int:
    root = tmp_path if root is None else root
    return main(
        ["--kitti", str(root), "--sequence", "03", "--out", str(tmp_path / "out"), "--no-progress", *extra]
    )


def test_missing_dataset_exits_2_naming_the_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert run_cli(tmp_path, root=tmp_path / "absent") == 2
    assert "missing folder" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_truncated_dataset_exits_2_naming_the_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    seq = make_layout(tmp_path)
    (seq / "image_1" / "000003.png").unlink()
    assert run_cli(tmp_path) == 2
    assert "has 4 images but" in capsys.readouterr().err


def test_missing_calibration_line_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    seq = make_layout(tmp_path)
    (seq / "calib.txt").write_text(CALIB.splitlines()[0] + "\n")
    assert run_cli(tmp_path) == 2
    assert "missing line P1" in capsys.readouterr().err


def test_corrupt_image_mid_run_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    seq = make_layout(tmp_path)
    (seq / "image_0" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert run_cli(tmp_path, "--no-loop-closing") == 2
    assert "000002.png" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--start", "7"], "start frame 7"),
        (["--start", "2", "--end", "1"], "end frame 1"),
        (["--start", "x"], "invalid int value"),
    ],
)
def test_bad_ranges_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, args: list[str], message: str
) -> None:
    make_layout(tmp_path)
    assert run_cli(tmp_path, *args) == 2
    assert message in capsys.readouterr().err


def test_missing_required_argument_exits_2(capsys: pytest.CaptureFixture) -> None:
    assert main(["--kitti", "x", "--sequence", "03"]) == 2
    assert "--out" in capsys.readouterr().err


def test_out_that_is_a_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    make_layout(tmp_path)
    (tmp_path / "out").write_text("")
    assert run_cli(tmp_path) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_untrackable_frames_still_give_complete_outputs(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """Images too small to hold features: every frame LOST, no keyframe, but one trajectory line per frame."""
    make_layout(tmp_path, frames=3)
    assert run_cli(tmp_path, "--no-loop-closing") == 0
    out = tmp_path / "out"
    assert len((out / "trajectory.txt").read_text().splitlines()) == 3
    assert (out / "keyframes.txt").read_text() == ""
    assert (out / "edges.csv").read_text() == "kind,a,b,distance\n"
    assert "3 frames not tracked OK" in capsys.readouterr().err
