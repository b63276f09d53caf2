"""KITTI odometry dataset layout: reader, validator and pose-file helpers.

Layout (Geiger, Lenz, Urtasun, "Are we ready for autonomous driving?", CVPR 2012)::

    ROOT/sequences/NN/image_0/000000.png ...   left grey images (rectified)
    ROOT/sequences/NN/image_1/000000.png ...   right grey images (rectified)
    ROOT/sequences/NN/calib.txt                lines "P0: 12 numbers", "P1: 12 numbers", ...
    ROOT/sequences/NN/times.txt                one timestamp (s) per frame
    ROOT/poses/NN.txt                          optional ground truth, one 3x4 camera-to-world per line

:meth:`KittiSequence.open` validates the whole layout before anything is read, so a broken or truncated
dataset fails early with a :class:`DatasetError` that names the offending file instead of failing in the
middle of a run.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from shared.camera import StereoCamera

__all__ = [
    "KITTI_CAMERA_HEIGHT_M",
    "DatasetError",
    "KittiSequence",
    "read_calibration",
    "read_poses_file",
    "write_poses_file",
]


class DatasetError(Exception):
    """The dataset on disk is missing, incomplete or malformed; the message names the file."""


def _parse_projection_lines(path: Path) -> dict[str, np.ndarray]:
    """Read ``NAME: 12 numbers`` lines of a KITTI calib.txt into 3x4 matrices (only P* lines are checked)."""
    matrices: dict[str, np.ndarray] = {}
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"cannot read calibration file {path}: {exc}") from exc
    for line_number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        name, sep, rest = line.partition(":")
        if not sep:
            raise DatasetError(f"{path}:{line_number}: expected 'NAME: numbers', got {line.strip()[:40]!r}")
        name = name.strip()
        if not name.startswith("P"):
            continue  # Tr / R0_rect lines are not needed for stereo odometry
        try:
            values = [float(v) for v in rest.split()]
        except ValueError as exc:
            raise DatasetError(f"{path}:{line_number}: {name} has a non-numeric value") from exc
        if len(values) != 12:
            raise DatasetError(f"{path}:{line_number}: {name} needs 12 numbers, found {len(values)}")
        matrices[name] = np.array(values, dtype=np.float64).reshape(3, 4)
    return matrices


def read_calibration(path: str | Path, width: int, height: int) -> StereoCamera:
    """Read a KITTI ``calib.txt`` (needs P0 and P1) into a :class:`StereoCamera`.

    Raises :class:`DatasetError` when the file is unreadable, P0 or P1 is missing, a line does not hold 12
    numbers, or the focal length / baseline are not positive.
    """
    path = Path(path)
    matrices = _parse_projection_lines(path)
    for name in ("P0", "P1"):
        if name not in matrices:
            raise DatasetError(f"{path}: missing line {name} (need P0 and P1, 12 numbers each)")
    p0, p1 = matrices["P0"], matrices["P1"]
    if p0[0, 0] <= 0 or p0[1, 1] <= 0 or p1[0, 0] <= 0:
        raise DatasetError(f"{path}: focal lengths must be positive (P0 fx={p0[0, 0]}, fy={p0[1, 1]})")
    baseline = -p1[0, 3] / p1[0, 0]
    if baseline <= 0:
        raise DatasetError(f"{path}: baseline -P1[0,3]/P1[0,0] = {baseline:.4f} m is not positive")
    return StereoCamera(
        fx=float(p0[0, 0]),
        fy=float(p0[1, 1]),
        cx=float(p0[0, 2]),
        cy=float(p0[1, 2]),
        baseline=float(baseline),
        width=int(width),
        height=int(height),
    )


def read_poses_file(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file (one row-major 3x4 camera-to-world matrix per line) into an (N, 4, 4) array.

    Blank lines are ignored. Raises :class:`DatasetError` naming the file and line when a line does not
    hold 12 numbers.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"cannot read pose file {path}: {exc}") from exc
    rows = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as exc:
            raise DatasetError(f"{path}:{line_number}: non-numeric value in pose line") from exc
        if len(values) != 12:
            raise DatasetError(f"{path}:{line_number}: a pose needs 12 numbers, found {len(values)}")
        rows.append(values)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        poses[:, :3, :4] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


def write_poses_file(path: str | Path, poses: np.ndarray) -> None:
    """Write (N, 4, 4) or (N, 3, 4) camera-to-world poses in KITTI format (12 numbers per line)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must have shape (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    lines = [" ".join(f"{v:.9e}" for v in pose[:3, :4].reshape(-1)) for pose in poses]
    Path(path).write_text("".join(line + "\n" for line in lines))


def _read_timestamps(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except OSError as exc:
        raise DatasetError(f"cannot read timestamps file {path}: {exc}") from exc
    values = []
    for line_number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values.append(float(line))
        except ValueError as exc:
            raise DatasetError(f"{path}:{line_number}: not a timestamp: {line.strip()[:40]!r}") from exc
    return np.asarray(values, dtype=np.float64)


def _read_grey(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise DatasetError(f"cannot read image {path} (missing, truncated or not an image)")
    return image

# The recording car's cameras sit 1.65 m above the road (Geiger, Lenz, Stiller, Urtasun, "Vision meets Robotics:
# The KITTI Dataset", IJRR 2013, sensor setup); the synthetic town, written in this layout, uses the same height.
KITTI_CAMERA_HEIGHT_M = 1.65


class KittiSequence:
    """One validated KITTI odometry stereo sequence, optionally restricted to frames ``[start, end)``.

    Positions ``i`` passed to :meth:`read` run from 0 to ``len(seq) - 1``; ``frame_indices[i]`` is the
    KITTI frame number (``start + i``). ``timestamps`` and ``ground_truth`` are restricted to the range.
    Create with :meth:`open`. ``camera_height``: the left camera's height above the road, in metres.
    """

    camera_height: float = KITTI_CAMERA_HEIGHT_M

    def __init__(
        self,
        root: Path,
        sequence: str,
        left_paths: list[Path],
        right_paths: list[Path],
        timestamps: np.ndarray,
        calibration: StereoCamera,
        ground_truth: np.ndarray | None,
        start: int,
    ) -> None:
        self.root = root
        self.sequence = sequence
        self._left_paths = left_paths
        self._right_paths = right_paths
        self.timestamps = timestamps
        self.calibration = calibration
        self.ground_truth = ground_truth
        self.start = start
        self.frame_indices = np.arange(start, start + len(left_paths))

    @classmethod
    def open(
        cls, root: str | Path, sequence: str | int, start: int | None = None, end: int | None = None
    ) -> KittiSequence:
        """Validate ``ROOT/sequences/NN`` and return the sequence restricted to frames ``[start, end)``.

        ``sequence`` may be ``"06"`` or ``6``. ``end`` is exclusive; ``None`` means the last frame.
        Raises :class:`DatasetError` for: missing folders, calib.txt or times.txt; left/right image
        counts or names that differ; a times.txt count different from the image count; calib lines
        without P0/P1 or without 12 numbers; a ground-truth file with a wrong line count or format; an
        unreadable first image; an empty or invalid frame range.
        """
        root = Path(root)
        name = f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence)
        seq_dir = root / "sequences" / name
        for folder in (root, seq_dir, seq_dir / "image_0", seq_dir / "image_1"):
            if not folder.is_dir():
                raise DatasetError(f"missing folder {folder}")
        for file in (seq_dir / "calib.txt", seq_dir / "times.txt"):
            if not file.is_file():
                raise DatasetError(f"missing file {file}")

        left = sorted((seq_dir / "image_0").glob("*.png"))
        right = sorted((seq_dir / "image_1").glob("*.png"))
        if not left:
            raise DatasetError(f"no PNG images in {seq_dir / 'image_0'}")
        if len(left) != len(right):
            raise DatasetError(
                f"{seq_dir / 'image_0'} has {len(left)} images but {seq_dir / 'image_1'} has {len(right)}"
            )
        mismatched = next((a for a, b in zip(left, right) if a.name != b.name), None)
        if mismatched is not None:
            raise DatasetError(f"left image {mismatched} has no right image of the same name in image_1")

        times = _read_timestamps(seq_dir / "times.txt")
        if len(times) != len(left):
            raise DatasetError(f"{seq_dir / 'times.txt'} has {len(times)} timestamps for {len(left)} images")

        ground_truth = None
        gt_path = root / "poses" / f"{name}.txt"
        if gt_path.is_file():
            ground_truth = read_poses_file(gt_path)
            if len(ground_truth) != len(left):
                raise DatasetError(f"{gt_path} has {len(ground_truth)} poses for {len(left)} images")

        first, last = cls._check_range(start, end, len(left))
        probe = _read_grey(left[first])
        calibration = read_calibration(seq_dir / "calib.txt", width=probe.shape[1], height=probe.shape[0])
        return cls(
            root=root,
            sequence=name,
            left_paths=left[first:last],
            right_paths=right[first:last],
            timestamps=times[first:last],
            calibration=calibration,
            ground_truth=None if ground_truth is None else ground_truth[first:last],
            start=first,
        )

    @staticmethod
    def _check_range(start: int | None, end: int | None, count: int) -> tuple[int, int]:
        first = 0 if start is None else int(start)
        last = count if end is None else int(end)
        if not 0 <= first < count:
            raise DatasetError(f"start frame {first} is outside the sequence (0..{count - 1})")
        if not first < last <= count:
            raise DatasetError(f"end frame {last} must be in ({first}, {count}] (end is exclusive)")
        return first, last

    def __len__(self) -> int:
        return len(self._left_paths)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Return the (left, right) grey uint8 images at position ``i`` (0-based within the range).

        Raises :class:`IndexError` for a position outside the range, :class:`DatasetError` when an image is
        unreadable or its size differs from the calibration's.
        """
        if not 0 <= i < len(self):
            raise IndexError(f"position {i} outside 0..{len(self) - 1}")
        images = []
        for path in (self._left_paths[i], self._right_paths[i]):
            image = _read_grey(path)
            if image.shape != (self.calibration.height, self.calibration.width):
                raise DatasetError(
                    f"image {path} is {image.shape[1]}x{image.shape[0]}, expected "
                    f"{self.calibration.width}x{self.calibration.height}"
                )
            images.append(image)
        return images[0], images[1]

    def image_paths(self, i: int) -> tuple[Path, Path]:
        """The (left, right) file paths at position ``i``."""
        return self._left_paths[i], self._right_paths[i]
