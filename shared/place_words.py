"""The global place descriptor every vehicle computes the same way: ORB bits hashed into fixed buckets.

Part of the fleet contract (docs/fleet.md): a place descriptor is only comparable across vehicles if every
SLAM computes it identically, so it is defined here, once, next to the message that carries it
(shared/messages.py ``PlaceDescriptor``).

Why not a bag-of-words vocabulary: none can be downloaded here, and one trained on one vehicle's drive would
have to be shipped to every other vehicle before they could meet. Instead the "words" are fixed bit subsets
of the 256-bit ORB descriptor (locality-sensitive hashing for Hamming space): ``TABLES`` tables, each reading
``BITS`` fixed bit positions of a descriptor as one bucket number. Two ORB descriptors of the same scene point
(Hamming distance ~20-40 of 256) fall in the same bucket of one table with probability (1 - d/256)^8 ~ 0.3-0.5;
two unrelated ones with 1/256. A keyframe's descriptor is the histogram of its features' buckets, one byte per
bucket (``PLACE_WORDS`` = 2048 bytes), so it costs 2 kB on the wire and a dot product to compare.

The bit positions come from a fixed seed, not from data: nothing to train, nothing to ship.

>>> rows = np.random.default_rng(1).integers(0, 256, (300, 32), dtype=np.uint8)
>>> words = place_words(rows)
>>> len(words), sum(words) == 300 * TABLES
(2048, True)
"""

from __future__ import annotations

import numpy as np

from shared.messages import ORB_BYTES, PLACE_WORDS

TABLES = 8
BITS = 8  # bits per bucket number: 256 buckets per table
BUCKETS = 1 << BITS
SEED = 20261222  # fixed: every vehicle must read the same bits

assert TABLES * BUCKETS == PLACE_WORDS


def _bit_positions() -> np.ndarray:
    """``(TABLES, BITS)`` distinct bit positions (0..255) per table, from the fixed seed."""
    rng = np.random.default_rng(SEED)
    return np.stack([rng.choice(ORB_BYTES * 8, BITS, replace=False) for _ in range(TABLES)])


POSITIONS = _bit_positions()
_WEIGHTS = (1 << np.arange(BITS)).astype(np.int64)


def buckets(descriptors: np.ndarray) -> np.ndarray:
    """``(N, TABLES)`` bucket numbers (offset per table into 0..PLACE_WORDS-1) of ``(N, 32)`` uint8 ORB rows."""
    rows = np.asarray(descriptors, np.uint8).reshape(-1, ORB_BYTES)
    bits = np.unpackbits(rows, axis=1)  # (N, 256)
    numbers = bits[:, POSITIONS] @ _WEIGHTS  # (N, TABLES)
    return numbers + np.arange(TABLES) * BUCKETS


def place_words(descriptors: np.ndarray) -> bytes:
    """The global descriptor of one keyframe: bucket counts of its ORB descriptors, saturated at 255."""
    counts = np.bincount(buckets(descriptors).ravel(), minlength=PLACE_WORDS)
    return np.minimum(counts, 255).astype(np.uint8).tobytes()


def words_vector(words: bytes) -> np.ndarray:
    """``PLACE_WORDS`` float32 counts of a descriptor's ``words``."""
    return np.frombuffer(words, np.uint8).astype(np.float32)


__all__ = ["BITS", "BUCKETS", "POSITIONS", "TABLES", "buckets", "place_words", "words_vector"]
