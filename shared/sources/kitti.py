"""A KITTI odometry sequence folder as a camera source, with the KITTI raw OXTS packets when they are beside it.

The folder given is the sequence itself (``ROOT/sequences/NN``); the reader and its checks are
:class:`shared.kitti.KittiSequence`. A dataset exported from KITTI raw may keep its OXTS GPS/IMU packets in
``ROOT/oxts`` (beside ``sequences/``): they become :class:`~shared.messages.GnssFix` messages on the frames'
clock (sample number / 100 Hz, shared/oxts.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.camera_source import SourceError, frame_rate
from shared.kitti import DatasetError, KittiSequence
from shared.messages import GnssFix
from shared.oxts import OxtsError, read_oxts_folder

GNSS_MARGIN_S = 0.5  # fixes this far outside the frames' time span still go out (the first frame's position)


def is_kitti_sequence(path: Path) -> bool:
    """A folder ``sequences/NN`` with any part of the layout (KittiSequence.open then names what is missing)."""
    parts = (path / "image_0", path / "image_1", path / "calib.txt", path / "times.txt")
    return path.parent.name == "sequences" and any(part.exists() for part in parts)


class KittiSource:
    """:class:`KittiSequence` behind the :class:`~shared.camera_source.CameraSource` protocol."""

    kind = "kitti"

    def __init__(self, seq: KittiSequence, oxts_dir: Path | None) -> None:
        self.seq = seq
        self.sequence = seq.sequence
        self.calibration = seq.calibration
        self.camera_height: float | None = seq.camera_height
        self.timestamps = seq.timestamps
        self.frame_indices = seq.frame_indices
        self.ground_truth = seq.ground_truth
        self.rate_hz = frame_rate(seq.timestamps)
        self.warnings: list[str] = []
        self._gnss = self._read_gnss(oxts_dir) if oxts_dir is not None else []

    @classmethod
    def open(cls, folder: str | Path, start: int | None = None, end: int | None = None) -> KittiSource:
        """The sequence folder ``ROOT/sequences/NN`` (checked by KittiSequence.open)."""
        folder = Path(folder)
        if folder.parent.name != "sequences":
            raise SourceError(f"{folder}: a KITTI source is a sequence folder ROOT/sequences/NN")
        seq = KittiSequence.open(folder.parent.parent, folder.name, start, end)
        oxts = folder.parent.parent / "oxts"
        return cls(seq, oxts if oxts.is_dir() else None)

    @classmethod
    def from_root(cls, root: str | Path, sequence: str, start: int | None = None,
                  end: int | None = None) -> KittiSource:
        """``--kitti ROOT --sequence NN``."""
        seq = KittiSequence.open(root, sequence, start, end)
        oxts = Path(root) / "oxts"
        return cls(seq, oxts if oxts.is_dir() else None)

    def _read_gnss(self, oxts_dir: Path) -> list[GnssFix]:
        try:
            packets = read_oxts_folder(oxts_dir, on_error=self.warnings.append)
        except OxtsError as exc:
            self.warnings.append(str(exc))
            return []
        first, last = float(self.timestamps[0]) - GNSS_MARGIN_S, float(self.timestamps[-1]) + GNSS_MARGIN_S
        return [GnssFix(self.sequence, p.time, p.latitude, p.longitude, p.altitude, p.accuracy)
                for p in packets if first <= p.time <= last]

    def __len__(self) -> int:
        return len(self.seq)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return self.seq.read(i)

    def gnss(self) -> list[GnssFix]:
        return list(self._gnss)

    def imu(self) -> list:
        return []


__all__ = ["DatasetError", "KittiSource", "is_kitti_sequence"]
