"""The anchor grid of YOLOX's decoupled head and the decoding of its raw box rows (Ge et al. 2021, anchor-free).

For stride ``s`` in 8/16/32 and cell ``(gx, gy)`` (row-major): ``cx = (x + gx) * s``, ``cy = (y + gy) * s``,
``w = exp(w) * s``, ``h = exp(h) * s``. Used by the detector's post-processing and by the start-up probe.
"""

from __future__ import annotations

import functools

import numpy as np

from services.detector.model import STRIDES


@functools.lru_cache(maxsize=8)
def anchor_grid(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per-anchor ``(gx, gy)`` cell offsets ``(N, 2)`` and stride ``(N, 1)`` for input ``size`` (H, W)."""
    h, w = size
    grids, strides = [], []
    for s in STRIDES:
        gy, gx = np.meshgrid(np.arange(h // s), np.arange(w // s), indexing="ij")
        grids.append(np.stack((gx.ravel(), gy.ravel()), axis=1))
        strides.append(np.full((gx.size, 1), s))
    return np.concatenate(grids).astype(np.float32), np.concatenate(strides).astype(np.float32)


def decode_boxes(raw: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Raw ``(N, >=4)`` regression rows -> ``(N, 4)`` ``x1, y1, x2, y2`` boxes in network-input pixels."""
    grid, stride = anchor_grid(size)
    if raw.shape[0] != grid.shape[0]:
        raise ValueError(f"raw output has {raw.shape[0]} rows, input size {size} needs {grid.shape[0]}")
    centre = (raw[:, :2] + grid) * stride
    half = np.exp(raw[:, 2:4]) * stride / 2.0
    return np.concatenate((centre - half, centre + half), axis=1)
