"""Plain helper of the replay: the up-front image check (no bus). The pacing itself is the camera-source
protocol's (shared/camera_source.py, ``publish_recorded``)."""

from __future__ import annotations

from shared.camera_source import CameraSource
from shared.progress import progress_bar


def verify_images(seq: CameraSource, progress: bool = True) -> None:
    """Decode every image once so that a corrupt file stops the replay before it starts."""
    for i in progress_bar(range(len(seq)), desc="checking images", unit="pair", enabled=progress, leave=False):
        seq.read(i)
