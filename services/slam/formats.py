"""Trajectory files in the formats evaluation tools read (evo, the TUM RGB-D and KITTI benchmarks).

- **KITTI** (``*.kitti``): one pose per line, the 12 numbers of the camera-to-world 3x4 matrix, row-major.
  No timestamps: poses are matched by line number, so a reference must have the same frames.
- **TUM** (``*.tum``): ``timestamp tx ty tz qx qy qz qw`` per line (Sturm et al., "A Benchmark for the
  Evaluation of RGB-D SLAM Systems", IROS 2012). The quaternion is Hamilton, scalar last, as scipy's
  ``Rotation.as_quat()`` returns it; evo associates poses by timestamp.

Both describe the camera (KITTI left camera: x right, y down, z forward) in the frame of the first one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from shared.kitti import write_poses_file

FORMATS = ("kitti", "tum")


def tum_lines(timestamps: np.ndarray, poses: np.ndarray) -> list[str]:
    """TUM lines for (N,) timestamps in seconds and (N, 4, 4) or (N, 3, 4) camera-to-world poses."""
    poses = np.asarray(poses, dtype=np.float64)
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) != len(timestamps):
        raise ValueError(f"need (N, 4, 4) poses and N timestamps, got {poses.shape} and {timestamps.shape}")
    if len(poses) == 0:
        return []
    quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x, y, z, w
    return [f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *q))
            for t, pose, q in zip(timestamps, poses, quaternions)]


def write_tum_file(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    Path(path).write_text("".join(line + "\n" for line in tum_lines(timestamps, poses)))


def parse_formats(text: str) -> tuple[str, ...]:
    """``"tum,kitti"`` -> ("tum", "kitti"); raises ValueError naming an unknown format."""
    names = tuple(dict.fromkeys(part.strip().lower() for part in text.split(",") if part.strip()))
    unknown = [n for n in names if n not in FORMATS]
    if unknown or not names:
        raise ValueError(f"unknown trajectory format {', '.join(unknown) or repr(text)}; use {' or '.join(FORMATS)}")
    return names


def write_trajectories(out_dir: Path, formats: tuple[str, ...], frame_times: np.ndarray, frame_poses: np.ndarray,
                       keyframe_times: np.ndarray, keyframe_poses: np.ndarray) -> list[Path]:
    """``trajectory.<fmt>`` (every frame) and ``keyframes.<fmt>`` (keyframes in id order); returns the files."""
    written = []
    for fmt in formats:
        for stem, times, poses in (("trajectory", frame_times, frame_poses), ("keyframes", keyframe_times,
                                                                                keyframe_poses)):
            path = out_dir / f"{stem}.{fmt}"
            if fmt == "tum":
                write_tum_file(path, times, poses)
            else:
                write_poses_file(path, np.asarray(poses) if len(poses) else np.zeros((0, 3, 4)))
            written.append(path)
    return written
