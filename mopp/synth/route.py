"""Routes for the synthetic town: the built-in loop drive, and a real drive read from a KITTI poses file.

A :class:`Route` holds the camera poses the sequence is rendered from (KITTI convention: camera-to-world
4x4, camera x right, y down, z forward, first pose the identity) and the street centrelines the town is
built around. The ground is the plane ``y = camera_height`` (y points down); every pose is level (no pitch,
no roll) at ``y = 0``, which lets the renderer compute ground depth per image row.

Ground-plane coordinates are ``(x, z)`` pairs; a heading ``theta`` is the angle from +z towards +x, so the
forward vector is ``(sin theta, cos theta)`` and the right-hand normal ``(cos theta, -sin theta)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.kitti import read_poses_file

FRAME_DT = 0.1  # s, the KITTI camera rate (10 Hz)
LANE_OFFSET = 1.75  # m, from the street centreline to the centre of the right-hand driving lane


class RouteError(ValueError):
    """A route cannot be built from the given parameters or poses."""


@dataclass(frozen=True)
class Route:
    """Camera poses to render and the street centrelines the town is built along.

    ``poses``: (N, 4, 4) camera-to-world, level, first the identity. ``streets``: list of (M, 2) polylines of
    street centrelines in ground coordinates ``(x, z)`` (a street appears once even if driven twice).
    """

    poses: np.ndarray
    streets: list[np.ndarray]

    @property
    def positions(self) -> np.ndarray:
        """(N, 2) ground-plane camera positions ``(x, z)``."""
        return self.poses[:, [0, 2], 3]

    @property
    def length(self) -> float:
        """Driven distance in metres (sum of camera-centre steps)."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())


def level_pose(x: float, z: float, heading: float) -> np.ndarray:
    """4x4 camera-to-world pose of a level camera at ground position ``(x, z)`` looking along ``heading``."""
    s, c = np.sin(heading), np.cos(heading)
    pose = np.eye(4)
    pose[:3, 0] = (c, 0.0, -s)  # camera x (right) = y_down x forward
    pose[:3, 2] = (s, 0.0, c)  # camera z (forward)
    pose[0, 3], pose[2, 3] = x, z
    return pose


def _rounded_polyline(corners: np.ndarray, radius: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample a polyline with circular fillets of ``radius`` at its inner corners.

    Returns ``(points (K, 2), headings (K,))`` spaced about ``step`` metres apart.
    """
    pts: list[np.ndarray] = []
    cur = corners[0].astype(float)
    for i in range(1, len(corners)):
        a, b = corners[i - 1].astype(float), corners[i].astype(float)
        d_in = (b - a) / np.linalg.norm(b - a)
        if i + 1 < len(corners):
            d_out = corners[i + 1] - b
            d_out = d_out / np.linalg.norm(d_out)
            turn = np.arctan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], float(d_in @ d_out))
            cut = radius * np.tan(abs(turn) / 2.0) if abs(turn) > 1e-6 else 0.0
        else:
            d_out, turn, cut = d_in, 0.0, 0.0
        seg_end = b - d_in * cut
        n = max(int(np.ceil(np.linalg.norm(seg_end - cur) / step)), 1)
        pts.extend(cur + (seg_end - cur) * t for t in np.arange(n) / n)
        cur = seg_end
        if cut > 0.0:
            # Circle centre lies on the inner side of the turn; sweep the arc from d_in to d_out.
            left = np.array([-d_in[1], d_in[0]])  # normal on the side the turn goes towards
            side = np.sign(turn)
            centre = seg_end + side * left * radius
            start = np.arctan2(*(seg_end - centre)[::-1])
            n_arc = max(int(np.ceil(radius * abs(turn) / step)), 2)
            for t in np.arange(n_arc) / n_arc:
                ang = start + t * turn
                pts.append(centre + radius * np.array([np.cos(ang), np.sin(ang)]))
            cur = b + d_out * cut
    pts.append(cur)
    points = np.asarray(pts)
    diffs = np.diff(points, axis=0)
    headings = np.arctan2(diffs[:, 0], diffs[:, 1])
    headings = np.append(headings, headings[-1])
    return points, np.unwrap(headings)


def _speed_profile(
    points: np.ndarray, headings: np.ndarray, v_max: float, lat_acc: float, lon_acc: float
) -> np.ndarray:
    """Speed at each sample: capped by lateral acceleration in curves, with limited accel/decel
    (a forward and a backward pass)."""
    ds = np.linalg.norm(np.diff(points, axis=0), axis=1)
    curvature = np.abs(np.gradient(headings)) / np.maximum(np.append(ds, ds[-1]), 1e-6)
    # Smooth curvature over ~2 m so the fillet tangency does not cause speed spikes.
    kernel = np.ones(41) / 41.0
    curvature = np.convolve(np.pad(curvature, 20, mode="edge"), kernel, mode="valid")
    v = np.minimum(v_max, np.sqrt(lat_acc / np.maximum(curvature, 1e-9)))
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * lon_acc * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * lon_acc * ds[i]))
    return v


def _frames_along(points: np.ndarray, headings: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    """Sample (x, z, heading) every ``dt`` seconds when driving the path at ``speed``."""
    ds = np.linalg.norm(np.diff(points, axis=0), axis=1)
    t = np.concatenate(([0.0], np.cumsum(ds / np.maximum(0.5 * (speed[1:] + speed[:-1]), 0.1))))
    frame_t = np.arange(0.0, t[-1], dt)
    return np.stack(
        [
            np.interp(frame_t, t, points[:, 0]),
            np.interp(frame_t, t, points[:, 1]),
            np.interp(frame_t, t, headings),
        ],
        axis=1,
    )


def _to_first_camera(xzh: np.ndarray, streets: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Re-express samples and streets so that the first camera sits at the origin looking along +z."""
    x0, z0, h0 = xzh[0]
    c, s = np.cos(h0), np.sin(h0)
    # Rotation by -h0 about the vertical axis in (x, z): heading h -> h - h0.
    rot = np.array([[c, -s], [s, c]])

    def move(p: np.ndarray) -> np.ndarray:
        return (p - (x0, z0)) @ rot.T

    out = xzh.copy()
    out[:, :2] = move(xzh[:, :2])
    out[:, 2] -= h0
    return out, [move(st) for st in streets]


def _drive_two_blocks(corners: np.ndarray, b: float, corner_radius: float, v_max: float, lat_acc: float,
                      lon_acc: float, dt: float) -> Route:
    """Drive the street-centreline polyline ``corners`` (rounded corners, right-hand lane, speed limited by
    lateral and longitudinal acceleration) through the two-block street grid of side ``b``."""
    centre, heads = _rounded_polyline(corners, corner_radius, step=0.05)
    right = np.stack([np.cos(heads), -np.sin(heads)], axis=1)
    lane = centre + LANE_OFFSET * right
    speed = _speed_profile(lane, heads, v_max, lat_acc, lon_acc)
    xzh = _frames_along(lane, heads, speed, dt)
    streets = [
        np.array(s, float)
        for s in ([(-b, 0), (b, 0)], [(-b, b), (b, b)], [(-b, 0), (-b, b)], [(0, 0), (0, b)], [(b, 0), (b, b)])
    ]
    xzh, streets = _to_first_camera(xzh, streets)
    poses = np.stack([level_pose(x, z, h) for x, z, h in xzh]) + 0.0  # no "-0" in the files
    return Route(poses=poses, streets=streets)


def builtin_route(
    block: float = 36.0,
    corner_radius: float = 9.0,
    v_max: float = 12.0,
    lat_acc: float = 4.5,
    lon_acc: float = 3.0,
    dt: float = FRAME_DT,
) -> Route:
    """The default drive: around block A, then around blocks A+B (a detour), right-hand traffic.

    Two blocks of ``block`` metres (street centreline spacing) side by side: A spans x in [-block, 0],
    B x in [0, block], both z in [0, block]. The car first circles A anticlockwise (seen from above, left
    turns), passes the start and circles A+B, so three sides of A are driven twice in the same direction
    (loop closures) and the middle street x = 0 is an alternative path for the planner. With the defaults:
    about 330 m, about 370 frames at 10 Hz, 12 m/s on straights, ~6.5 m/s in corners.
    """
    if block <= 2 * corner_radius + 4 or corner_radius <= LANE_OFFSET:
        raise RouteError(f"block {block} m must exceed 2 * corner radius ({corner_radius} m) + 4 m")
    b = block
    # Street-centreline corners of the drive (x, z). Left turns are towards -x when heading +z.
    corners = np.array([(0, 0), (0, b), (-b, b), (-b, 0), (b, 0), (b, b), (-b, b), (-b, 0), (0, 0)], float)
    corners[0] = (0, 2.0)  # start just past the southern junction, already on the middle street
    corners[-1] = (-0.5 * b, 0)  # stop mid-block: the bottom of A is re-driven but the start is not reached
    # The second pass crosses the middle junctions straight on: (-b, 0) -> (b, 0) is one straight.
    return _drive_two_blocks(corners, b, corner_radius, v_max, lat_acc, lon_acc, dt)


def short_route(
    block: float = 27.0,
    corner_radius: float = 9.0,
    revisit: float = 32.0,
    v_max: float = 12.0,
    lat_acc: float = 4.5,
    lon_acc: float = 3.0,
    dt: float = FRAME_DT,
) -> Route:
    """A short drive for tests: once around one block, then on past the start for about ``revisit`` metres.

    Block A spans x in [-block, 0], z in [0, block] (street centrelines). The car starts on the east street
    heading north, circles A anticlockwise (left turns) and drives the east street and the north-east corner
    again in the same direction: ``revisit`` m of street centreline re-driven (the lane is within 1 m of the
    first pass over about 39 m with the defaults), enough for a loop closure. The pose graph is then a ring
    round the block: between two places the planner has the way round either side of the block. The
    streets of block B (x in [0, block]) are laid out too, so the town looks like the default one and the
    east street has real junctions. With the defaults: about 145 m, about 190 frames at 10 Hz.
    """
    if block <= 2 * corner_radius + 4 or corner_radius <= LANE_OFFSET:
        raise RouteError(f"block {block} m must exceed 2 * corner radius ({corner_radius} m) + 4 m")
    if not 0.0 < revisit <= 2 * block:
        raise RouteError(f"revisit must be in (0, 2 * block = {2 * block}] m, got {revisit}")
    b = block
    start_z = 2.0
    # Length of the first pass re-driven after the last corner: the straight up the east street from the
    # end of the last fillet, the corner, then along the north street.
    straight = b - corner_radius - max(start_z, corner_radius)
    arc = 0.5 * np.pi * corner_radius
    west = max(revisit - straight - arc, 0.0)
    corners = np.array([(0, start_z), (0, b), (-b, b), (-b, 0), (0, 0), (0, b), (-corner_radius - west, b)], float)
    return _drive_two_blocks(corners, b, corner_radius, v_max, lat_acc, lon_acc, dt)


def long_route(block: float = 36.0, corner_radius: float = 9.0, v_max: float = 12.0, lat_acc: float = 4.5,
               lon_acc: float = 3.0, dt: float = FRAME_DT) -> Route:
    """The default drive and then on round block B and back along the south street: over a minute of camera.

    After the default drive (round A, round A+B) the car goes on up the middle street, clockwise round B
    (right turns), west along the whole south street and north up the west street to the north-west
    corner. With the defaults: about 570 m, about 640 frames at 10 Hz (64 s), every street driven at
    least twice. For tests that need a drive longer than a minute (the fault test at camera rate).
    """
    if block <= 2 * corner_radius + 4 or corner_radius <= LANE_OFFSET:
        raise RouteError(f"block {block} m must exceed 2 * corner radius ({corner_radius} m) + 4 m")
    b = block
    corners = np.array([(0, 0), (0, b), (-b, b), (-b, 0), (b, 0), (b, b), (-b, b), (-b, 0), (0, 0),
                        (0, b), (b, b), (b, 0), (-b, 0), (-b, 0.75 * b)], float)
    corners[0] = (0, 2.0)  # start just past the southern junction, as the default drive does
    return _drive_two_blocks(corners, b, corner_radius, v_max, lat_acc, lon_acc, dt)


ROUTES = {"default": builtin_route, "short": short_route, "long": long_route}


def named_route(name: str) -> Route:
    """The built-in route called ``name`` (see :data:`ROUTES`); raises RouteError for an unknown name."""
    try:
        make = ROUTES[name]
    except KeyError:
        raise RouteError(f"unknown route {name!r}; built-in routes: {', '.join(ROUTES)}") from None
    return make()


def _dedupe_streets(track: np.ndarray, min_gap: float, skip: float) -> list[np.ndarray]:
    """Split a driven track into street pieces, dropping parts that re-drive an earlier part.

    A sample is dropped when it lies within ``min_gap`` metres of a sample more than ``skip`` metres of
    path earlier (a revisit); the remaining runs become separate polylines.
    """
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(track, axis=0), axis=1))))
    keep = np.ones(len(track), bool)
    for i in range(len(track)):
        earlier = arc < arc[i] - skip
        if earlier.any() and np.min(np.linalg.norm(track[earlier] - track[i], axis=1)) < min_gap:
            keep[i] = False
    pieces, start = [], None
    for i, k in enumerate(np.append(keep, False)):
        if k and start is None:
            start = i
        elif not k and start is not None:
            if i - start >= 2:
                pieces.append(track[start:i])
            start = None
    return pieces


def route_from_kitti_poses(path: str | Path, every: int = 1, frames: int | None = None) -> Route:
    """Follow a real drive: a KITTI poses file, every ``every``-th pose, at most ``frames`` poses.

    The poses are flattened to level poses on a flat ground (height, pitch and roll dropped; position and
    heading kept) and re-based so the first is the identity: the written ground truth is these flattened
    poses. The streets are the driven track shifted ``LANE_OFFSET`` to the left (right-hand traffic),
    with re-driven stretches kept once. Raises :class:`RouteError` on fewer than 2 poses or bad ``every``.
    """
    if every < 1:
        raise RouteError(f"--every must be >= 1, got {every}")
    raw = read_poses_file(path)[::every]
    if frames is not None:
        raw = raw[:frames]
    if len(raw) < 2:
        raise RouteError(f"{path}: need at least 2 poses after subsampling by {every}, got {len(raw)}")
    forward = raw[:, :3, 2]
    heads = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    xzh = np.stack([raw[:, 0, 3], raw[:, 2, 3], heads], axis=1)
    left = np.stack([-np.cos(heads), np.sin(heads)], axis=1)
    centre = xzh[:, :2] + LANE_OFFSET * left
    # Densify to ~1 m so street pieces are smooth, then keep each street once.
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))))
    fine = np.arange(0.0, arc[-1] + 1e-9, 1.0)
    dense = np.stack([np.interp(fine, arc, centre[:, 0]), np.interp(fine, arc, centre[:, 1])], axis=1)
    streets = _dedupe_streets(dense, min_gap=4.0, skip=30.0)
    xzh, streets = _to_first_camera(xzh, streets)
    poses = np.stack([level_pose(x, z, h) for x, z, h in xzh]) + 0.0  # no "-0" in the files
    return Route(poses=poses, streets=streets)


def truncate(route: Route, frames: int | None) -> Route:
    """The first ``frames`` poses of ``route`` (all when None); raises RouteError when frames < 2."""
    if frames is None:
        return route
    if frames < 2:
        raise RouteError(f"--frames must be >= 2, got {frames}")
    return Route(poses=route.poses[:frames], streets=route.streets)
