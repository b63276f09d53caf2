"""Plain helper of the replay: the up-front image check (no bus). The pacing itself is the camera-source
protocol's (shared/camera_source.py, ``publish_recorded``)."""

from __future__ import annotations

from tqdm import tqdm

from shared.camera_source import CameraSource


def verify_images(seq: CameraSource, progress: bool = True) -> None:
    """Decode every image once so that a corrupt file stops the replay before it starts."""
    for i in tqdm(range(len(seq)), desc="checking images", unit="pair", disable=not progress, leave=False):
        seq.read(i)
