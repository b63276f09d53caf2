"""An EuRoC ASL folder (``mav0/`` or its parent) as a camera source.

Layout (Burri et al., "The EuRoC micro aerial vehicle datasets", IJRR 2016)::

    mav0/cam0/data.csv, sensor.yaml, data/<ns>.png    left
    mav0/cam1/data.csv, sensor.yaml, data/<ns>.png    right
    mav0/imu0/data.csv                                ns, gyro xyz (rad/s), accel xyz (m/s^2)

``sensor.yaml`` starts with OpenCV's ``%YAML:1.0`` directive, which PyYAML refuses; ``cv2.FileStorage`` reads
it. The images are raw (radial-tangential distortion, not rectified): the rectification is computed once
from both cameras' intrinsics, distortion and ``T_BS`` (body <- sensor), the stereo extrinsic being
``inv(T_BS_cam1) @ T_BS_cam0`` (shared/sources/rectify.py). Timestamps are seconds since the first frame;
the IMU is on the same clock. A ``data.csv`` line that names a missing PNG, or a left frame with no right
frame of the same time, is one warning line and the rest plays.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from shared.camera_source import SourceError, imu_batches
from shared.messages import ImuSamples
from shared.sources.rectify import StereoRectifier, from_extrinsics

SUPPORTED_DISTORTION = ("radial-tangential", "radtan", "plumb_bob")


def euroc_root(path: Path) -> Path | None:
    """``path`` itself when it is ``mav0``-like (holds cam0/ and cam1/), or its ``mav0`` child; else None."""
    for candidate in (path, path / "mav0"):
        if (candidate / "cam0" / "data.csv").is_file() and (candidate / "cam1").is_dir():
            return candidate
    return None


def _numbers(storage: cv2.FileStorage, name: str, path: Path, count: int) -> np.ndarray:
    node = storage.getNode(name)
    if not node.empty() and node.isMap():
        node = node.getNode("data")
    if node.empty() or not node.isSeq() or node.size() != count:
        raise SourceError(f"{path}: '{name}' must hold {count} numbers")
    return np.array([node.at(i).real() for i in range(count)], dtype=np.float64)


def read_camera_yaml(path: Path) -> dict:
    """Intrinsics K, distortion D, T_BS, resolution and rate of one EuRoC ``sensor.yaml``."""
    if not path.is_file():
        raise SourceError(f"missing file {path}")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV's parser error surfaces as either
        cause = " ".join(str(exc).split())[-100:]
        raise SourceError(f"{path}: not a readable sensor.yaml ({cause})") from None
    if not storage.isOpened():
        raise SourceError(f"{path}: not a readable sensor.yaml")
    try:
        model = storage.getNode("camera_model").string()
        distortion = storage.getNode("distortion_model").string()
        if model != "pinhole" or distortion not in SUPPORTED_DISTORTION:
            raise SourceError(f"{path}: camera_model {model!r} / distortion_model {distortion!r} is not supported "
                              f"(pinhole with {', '.join(SUPPORTED_DISTORTION)})")
        fu, fv, cu, cv = _numbers(storage, "intrinsics", path, 4)
        width, height = (int(v) for v in _numbers(storage, "resolution", path, 2))
        rate = storage.getNode("rate_hz").real()
        return {"K": np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]]),
                "D": _numbers(storage, "distortion_coefficients", path, 4),
                "T_BS": _numbers(storage, "T_BS", path, 16).reshape(4, 4),
                "size": (width, height), "rate_hz": float(rate)}
    finally:
        storage.release()


def read_data_csv(path: Path) -> list[tuple[int, str]]:
    """``(timestamp ns, file name)`` rows of a ``data.csv``; a malformed line is a SourceError naming it."""
    if not path.is_file():
        raise SourceError(f"missing file {path}")
    rows = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2 or not parts[0].isdigit():
            raise SourceError(f"{path}:{number}: expected '<timestamp ns>,<file>', got {line.strip()[:40]!r}")
        rows.append((int(parts[0]), parts[1]))
    if not rows:
        raise SourceError(f"{path}: no frames")
    return rows


def read_imu_csv(path: Path, t0_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds since t0, gyro (N,3), accel (N,3)) of ``imu0/data.csv``."""
    try:
        table = np.loadtxt(path, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
        stamps = np.loadtxt(path, delimiter=",", comments="#", dtype=np.int64, usecols=0, ndmin=1)
    except (OSError, ValueError) as exc:
        raise SourceError(f"{path}: not an IMU table of 7 numbers a line ({exc})") from None
    if table.shape[1] != 7:
        raise SourceError(f"{path}: an IMU line has 7 numbers, got {table.shape[1]}")
    return (stamps - t0_ns) * 1e-9, table[:, 1:4], table[:, 4:7]


def _read_grey(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise SourceError(f"cannot read image {path} (missing, truncated or not an image)")
    return image


class EurocSource:
    """A validated EuRoC stereo recording behind the CameraSource protocol (rectified on read)."""

    kind = "euroc"
    camera_height: float | None = None  # not in the format: --camera-height on the detector gives it

    def __init__(self, root: Path, pairs: list[tuple[int, Path, Path]], rectifier: StereoRectifier,
                 rate_hz: float, imu: list[ImuSamples], warnings: list[str], first: int) -> None:
        self.root = root
        self.sequence = root.parent.name if root.name == "mav0" else root.name
        self._pairs = pairs
        self.rectifier = rectifier
        self.calibration = rectifier.camera
        self.rate_hz = rate_hz
        t0 = pairs[0][0]
        self.timestamps = np.array([(ns - t0) * 1e-9 for ns, _, _ in pairs])
        self.frame_indices = np.arange(first, first + len(pairs))
        self.ground_truth = None
        self.warnings = warnings
        self._imu = imu

    @classmethod
    def open(cls, path: str | Path, start: int | None = None, end: int | None = None) -> EurocSource:
        root = euroc_root(Path(path))
        if root is None:
            raise SourceError(f"{path}: not an EuRoC folder (need mav0/cam0/data.csv and mav0/cam1)")
        warnings: list[str] = []
        left_cam, right_cam = read_camera_yaml(root / "cam0" / "sensor.yaml"), read_camera_yaml(root / "cam1" /
                                                                                                 "sensor.yaml")
        if left_cam["size"] != right_cam["size"]:
            raise SourceError(f"{root}: cam0 is {left_cam['size']} but cam1 is {right_cam['size']}")
        pairs = cls._pair(root, warnings)
        first = 0 if start is None else int(start)
        last = len(pairs) if end is None else int(end)
        if not 0 <= first < last <= len(pairs):
            raise SourceError(f"{root}: frame range [{first}, {last}) is outside 0..{len(pairs)}")
        pairs = pairs[first:last]
        probe = _read_grey(pairs[0][1])
        if (probe.shape[1], probe.shape[0]) != left_cam["size"]:
            raise SourceError(f"image {pairs[0][1]} is {probe.shape[1]}x{probe.shape[0]}, but "
                              f"{root / 'cam0' / 'sensor.yaml'} says {left_cam['size'][0]}x{left_cam['size'][1]}")
        right_from_left = np.linalg.inv(right_cam["T_BS"]) @ left_cam["T_BS"]
        rectifier = from_extrinsics(left_cam["K"], left_cam["D"], right_cam["K"], right_cam["D"], left_cam["size"],
                                    right_from_left[:3, :3], right_from_left[:3, 3])
        imu: list[ImuSamples] = []
        imu_csv = root / "imu0" / "data.csv"
        if imu_csv.is_file():
            name = root.parent.name if root.name == "mav0" else root.name
            try:
                t, gyro, accel = read_imu_csv(imu_csv, pairs[0][0])
            except SourceError as exc:  # the IMU is optional: the frames still play
                warnings.append(f"{exc}; no IMU samples are published")
            else:
                keep = (t >= -IMU_MARGIN_S) & (t <= (pairs[-1][0] - pairs[0][0]) * 1e-9 + IMU_MARGIN_S)
                imu = imu_batches(name, t[keep], gyro[keep], accel[keep])
        return cls(root, pairs, rectifier, left_cam["rate_hz"], imu, warnings, first)

    @staticmethod
    def _pair(root: Path, warnings: list[str]) -> list[tuple[int, Path, Path]]:
        """Left and right rows of the same timestamp whose PNGs exist; the rest are counted in warnings."""
        rows = {}
        for side in ("cam0", "cam1"):
            csv = root / side / "data.csv"
            present, missing = {}, []
            for ns, name in read_data_csv(csv):
                image = root / side / "data" / name
                if image.is_file():
                    present[ns] = image
                else:
                    missing.append(image)
            if missing:
                warnings.append(f"{csv} names {len(missing)} missing PNG(s) (first: {missing[0]}); "
                                "their frames are skipped")
            rows[side] = present
        common = sorted(set(rows["cam0"]) & set(rows["cam1"]))
        unpaired = len(rows["cam0"]) + len(rows["cam1"]) - 2 * len(common)
        if unpaired:
            warnings.append(f"{root}: {unpaired} frame(s) of cam0/cam1 have no partner of the same timestamp")
        if not common:
            raise SourceError(f"{root}: no stereo pair (cam0 and cam1 share no timestamp with an existing PNG)")
        return [(ns, rows["cam0"][ns], rows["cam1"][ns]) for ns in common]

    def __len__(self) -> int:
        return len(self._pairs)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        _, left_path, right_path = self._pairs[i]
        left, right = _read_grey(left_path), _read_grey(right_path)
        size = (self.calibration.height, self.calibration.width)
        for path, image in ((left_path, left), (right_path, right)):
            if image.shape != size:
                raise SourceError(f"image {path} is {image.shape[1]}x{image.shape[0]}, expected "
                                  f"{size[1]}x{size[0]}")
        return self.rectifier(left, right)

    def gnss(self) -> list:
        return []

    def imu(self) -> list[ImuSamples]:
        return list(self._imu)


IMU_MARGIN_S = 0.5  # IMU samples this far outside the frames' span are kept (a filter's warm-up)

__all__ = ["EurocSource", "euroc_root", "read_camera_yaml", "read_data_csv"]
