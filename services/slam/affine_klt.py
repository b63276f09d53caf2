"""KLT with a predicted affine warp per image cell: tracks that do not slide on sheared road texture.

Pyramidal KLT (Bouguet) models a patch as translating only. A car's camera moving forward sees the road
ahead as a plane at a grazing angle: between two frames a road patch 10-20 m ahead stretches vertically
and shears sideways (the ground-plane homography), by 5-15 % per metre driven. KLT's translation-only
patch then slides toward the patch's centre of texture instead of following the point: on the KITTI 01
highway clip, where nearly every near point (< 40 baselines) lies on the road, the tracks seeded at the
true position were biased by 1-4 px (mean, at the true pose), which PnP turned into 0.1-0.4 deg of yaw
traded for 5-13 cm sideways per frame (docs/slam.md, "the highway clip").

The warp is predicted, not estimated: the tracker knows every point's 3-D position and the predicted
motion, so it knows where each point should land (``uv_guess``). In each cell of a grid over the source
image the least-squares affine map from the cell's source pixels to their guesses is the local warp that
the scene's structure and the motion imply (a plane's homography is locally affine). The source image is
warped by it (only the cell's region) and KLT tracks from the warped copy, whose patches already look like
the target's. This is the affine case of Shi and Tomasi's "Good features to track" (CVPR 1994) with the
affine parameters predicted from the motion, and it generalises the scale-only
:func:`services.slam.tracking.track_scale_binned`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["AffineKltConfig", "cell_affine", "track_affine_cells"]


@dataclass(frozen=True)
class AffineKltConfig:
    """``rows`` x ``cols``: the grid (over the source image) whose cells get one warp each;
    ``min_points``: fewer points in a cell fit no warp (plain KLT there); ``min_distortion``: a warp whose
    linear part differs from the identity by less than this (largest singular value of ``A - I``) is not
    applied (the patch barely changes: KLT is exact enough); ``max_distortion``: a warp whose singular
    values leave [1 / this, this] is a bad fit (a cell mixing a near car and the far road): plain KLT.
    ``max_level``: pyramid levels for the warped cells (None: the caller's); the warped copy already puts
    each point at its predicted position, so a shallower pyramid suffices, and the crop's margin (the
    window at the coarsest level) shrinks with it.
    """

    rows: int = 4
    cols: int = 8
    min_points: int = 6
    min_distortion: float = 0.02
    max_distortion: float = 2.0
    max_level: int | None = 2


def cell_affine(source: np.ndarray, guess: np.ndarray) -> np.ndarray | None:
    """The least-squares 2x3 affine ``M`` with ``guess ~ M @ [source, 1]`` ((N, 2) each), None when the
    points do not span the plane (fewer than 3, or collinear).

    >>> src = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    >>> bool(np.allclose(cell_affine(src, src * [1.1, 1.2] + [3.0, -1.0]), [[1.1, 0, 3], [0, 1.2, -1]]))
    True
    >>> cell_affine(src[:2], src[:2]) is None
    True
    """
    if len(source) < 3:
        return None
    design = np.column_stack([source, np.ones(len(source))])
    solution, _, rank, _ = np.linalg.lstsq(design, guess, rcond=None)
    if rank < 3:
        return None
    return np.asarray(solution.T)


def _usable_warp(warp: np.ndarray | None, config: AffineKltConfig) -> bool:
    if warp is None:
        return False
    linear = warp[:, :2]
    singular = np.linalg.svd(linear, compute_uv=False)
    if singular.min() < 1.0 / config.max_distortion or singular.max() > config.max_distortion:
        return False
    return float(np.linalg.svd(linear - np.eye(2), compute_uv=False).max()) >= config.min_distortion


def track_affine_cells(
    source: np.ndarray,
    target: np.ndarray,
    uv_source: np.ndarray,
    uv_guess: np.ndarray,
    klt_params: dict,
    config: AffineKltConfig | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal KLT of ``uv_source`` (N, 2) from ``source`` into ``target``, seeded at ``uv_guess``, each
    grid cell's patches first warped by the cell's predicted affine (:func:`cell_affine`): returns
    ``(tracked (N, 2) float64, status (N,) bool)``. ``klt_params``: ``cv2.calcOpticalFlowPyrLK`` keywords
    (``winSize``, ``maxLevel``, ...). Cells without a usable warp are tracked together, plainly.

    Only the region around a warped cell's points is warped and tracked (a crop of both images with a
    margin of the window at the coarsest level), so the cost is that of plain KLT plus ~0.2 ms a cell.
    """
    config = config or AffineKltConfig()
    n = len(uv_source)
    tracked = np.zeros((n, 2))
    status = np.zeros(n, dtype=bool)
    if n == 0:
        return tracked, status
    height, width = source.shape[:2]
    col = np.clip((uv_source[:, 0] * config.cols / width).astype(np.int64), 0, config.cols - 1)
    row = np.clip((uv_source[:, 1] * config.rows / height).astype(np.int64), 0, config.rows - 1)
    cell = row * config.cols + col
    plain = np.ones(n, dtype=bool)
    window = int(klt_params.get("winSize", (21, 21))[0])
    cell_params = dict(klt_params)
    if config.max_level is not None:
        cell_params["maxLevel"] = min(config.max_level, int(klt_params.get("maxLevel", 3)))
    margin = (window // 2 + 2) * 2 ** int(cell_params.get("maxLevel", 3))
    for c in np.unique(cell):
        members = np.flatnonzero(cell == c)
        if len(members) < config.min_points:
            continue
        warp = cell_affine(uv_source[members].astype(np.float64), uv_guess[members].astype(np.float64))
        if not _usable_warp(warp, config):
            continue
        assert warp is not None
        start = uv_source[members] @ warp[:, :2].T + warp[:, 2]
        near = np.vstack([start, uv_guess[members]])
        x0, y0 = (np.floor(near.min(axis=0)) - margin).astype(int).clip(0)
        x1 = int(min(width, np.ceil(near[:, 0].max()) + margin + 1))
        y1 = int(min(height, np.ceil(near[:, 1].max()) + margin + 1))
        if x1 - x0 < window or y1 - y0 < window:
            continue
        shifted = warp.copy()
        shifted[:, 2] -= (x0, y0)  # the warped crop's pixel (0, 0) is the full image's (x0, y0)
        warped = cv2.warpAffine(source, shifted, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
        crop = np.ascontiguousarray(target[y0:y1, x0:x1])
        offset = np.array([x0, y0], dtype=np.float64)
        out, ok, _ = cv2.calcOpticalFlowPyrLK(
            warped, crop, np.ascontiguousarray(start - offset, dtype=np.float32).reshape(-1, 1, 2),
            np.ascontiguousarray(uv_guess[members] - offset, dtype=np.float32).reshape(-1, 1, 2), **cell_params,
        )
        tracked[members] = out.reshape(-1, 2) + offset
        status[members] = ok.reshape(-1).astype(bool)
        plain[members] = False
    if plain.any():
        out, ok, _ = cv2.calcOpticalFlowPyrLK(
            source, target, np.ascontiguousarray(uv_source[plain], dtype=np.float32).reshape(-1, 1, 2),
            np.ascontiguousarray(uv_guess[plain], dtype=np.float32).reshape(-1, 1, 2), **klt_params,
        )
        tracked[plain] = out.reshape(-1, 2)
        status[plain] = ok.reshape(-1).astype(bool)
    return tracked, status
