"""The place descriptor SLAM publishes per keyframe for the fleet, and the features it keeps to verify.

docs/fleet.md says why this descriptor: the keyframe's own ORB features (the ones the loop detector verifies
with), ``PLACE_FEATURES`` of them, plus the fixed-bit bucket histogram of shared/place_words.py as the global
descriptor that recognition ranks by. No image leaves the vehicle: 2 kB of words and 40 bytes a feature.

Which features: evenly spaced through the keyframe's list (the front end lists them in detection order,
which is spread over the image by its grid), so a subset still covers the whole view. The same subset is
kept here with its stereo points (``HeldPlace``) for ``<vehicle>/slam/verify``: what the fleet compares and
what the owner verifies against are the same features.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.slam.keyframes import Keyframe
from shared.messages import PlaceDescriptor
from shared.place_words import place_words

PLACES_PAGE = 500  # place descriptors per ``slam/places`` reply: ~9 MB, well under the 32 MB message limit
PLACE_FEATURES = 400  # 16 kB of features a keyframe: ~20-35 kB/s at KITTI's 1-2 keyframes/s, under 50 kB/s


@dataclass(frozen=True)
class HeldPlace:
    """One keyframe's features as its owner keeps them for verification (float32 to halve the memory)."""

    keypoints: np.ndarray  # (n, 2) float32 pixels
    descriptors: np.ndarray  # (n, 32) uint8
    points_cam: np.ndarray  # (n, 3) float32, metres in the keyframe's camera frame
    frame_index: int


def held_place(kf: Keyframe, limit: int = PLACE_FEATURES) -> HeldPlace:
    """The evenly spaced ``limit`` features of ``kf`` (all of them when it has fewer)."""
    n = len(kf.keypoints)
    take = np.linspace(0, n - 1, min(n, limit)).round().astype(int) if n else np.empty(0, int)
    return HeldPlace(np.asarray(kf.keypoints, np.float32)[take], np.asarray(kf.descriptors, np.uint8)[take],
                     np.asarray(kf.points_cam, np.float32)[take], int(kf.frame_index))


def place_descriptor(vehicle: str, keyframe: int, held: HeldPlace) -> PlaceDescriptor:
    """The bus message of one held place."""
    return PlaceDescriptor(vehicle, int(keyframe), held.frame_index, place_words(held.descriptors),
                           len(held.keypoints), np.ascontiguousarray(held.keypoints).tobytes(),
                           np.ascontiguousarray(held.descriptors).tobytes())


def vehicle_of_namespace(namespace: str) -> str:
    """The vehicle a SLAM maps for: the last chunk of its namespace (``mopp/car1`` -> ``car1``)."""
    return namespace.rsplit("/", 1)[-1]


__all__ = ["PLACES_PAGE", "PLACE_FEATURES", "HeldPlace", "held_place", "place_descriptor", "vehicle_of_namespace"]
