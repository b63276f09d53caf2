"""Places as the fleet keeps them: one vehicle keyframe's global descriptor and verification features.

A :class:`~shared.messages.PlaceDescriptor` has passed ``decode`` (sizes, finite keypoints) before it gets
here; :func:`place_from_message` adds the fleet's own refusals (too few features to verify anything, a
vehicle name that is not the namespace it came from) and turns the bucket counts into the vector that
recognition compares.

Why square roots: bucket counts are bursty (a brick wall puts dozens of features in a few buckets); the
square root (the Hellinger kernel) keeps one busy texture from dominating the similarity, as it does for
bag-of-words image retrieval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.messages import PlaceDescriptor
from shared.place_words import words_vector

MIN_FEATURES = 30  # fewer than the owner's min_matches (services/slam/loop_closing.py): cannot verify


class PlaceRefused(ValueError):
    """A place descriptor the fleet does not take (one line: why)."""


@dataclass(frozen=True)
class Place:
    """One keyframe of one vehicle, as recognition sees it (``keyframe`` is the vehicle's own id)."""

    vehicle: str
    keyframe: int
    frame_index: int
    root_counts: np.ndarray  # sqrt of the bucket counts, float32 (PLACE_WORDS,)
    message: PlaceDescriptor  # what a verify request sends to the candidate's owner


def place_from_message(message: PlaceDescriptor, vehicle: str) -> Place:
    """The :class:`Place` of ``message`` received in ``vehicle``'s namespace, or :class:`PlaceRefused`."""
    if message.vehicle != vehicle:
        raise PlaceRefused(f"descriptor names vehicle {message.vehicle!r} but came from {vehicle!r}")
    if message.n < MIN_FEATURES:
        raise PlaceRefused(f"keyframe {message.keyframe} has {message.n} features, fewer than {MIN_FEATURES}")
    counts = words_vector(message.words)
    if not counts.any():
        raise PlaceRefused(f"keyframe {message.keyframe} has an empty global descriptor")
    return Place(vehicle, message.keyframe, message.frame_index, np.sqrt(counts), message)


__all__ = ["MIN_FEATURES", "Place", "PlaceRefused", "place_from_message"]
