"""Procedural town laid out around a route's streets: ground map, buildings, parked vehicles.

Deterministic per seed. All geometry is in ground-plane coordinates ``(x, z)`` of the KITTI world frame
(the first camera); the ground is the plane ``y = camera_height`` (y down).

Street cross-section (from the centreline outwards, both sides): driving lane to ``LANE_WIDTH``, parking
lane to ``ROAD_HALF``, pavement to ``ROAD_HALF + SIDEWALK``, then building frontages (with random setbacks).
Buildings are rectangles placed along both sides of every street and rejected where they would cover a
street, the pavement, the camera's path or another building; so re-driven streets and block interiors
sort themselves out, for the built-in grid and for a real drive alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mopp.synth import textures
from mopp.synth.route import Route

LANE_WIDTH = 3.3
ROAD_HALF = 5.3
SIDEWALK = 2.3
CAMERA_HEIGHT = 1.65  # m above the ground: the default rig's (KITTI's left camera); generate_town takes any


@dataclass(frozen=True)
class Building:
    """A box building: ``footprint`` (4, 2) ground corners in order, ``height`` m, ``seed`` for its textures.

    Face ``i`` runs from corner ``i`` to ``i + 1``; face 0 is the street front.
    """

    id: int
    footprint: np.ndarray
    height: float
    seed: int


@dataclass(frozen=True)
class Vehicle:
    """A parked vehicle. ``position`` (x, y, z): centre of its footprint on the ground; ``yaw``: heading of
    its front (angle from +z towards +x); ``size``: (length, width, height) m; ``shade``: body grey 0-255;
    ``seed``: shape variations."""

    id: int
    cls: str
    position: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    shade: int
    seed: int


@dataclass(frozen=True)
class GroundMap:
    """Top-down ground texture: pixel (row, col) is ground point ``x = x0 + col * res``,
    ``z = z0 + row * res``."""

    image: np.ndarray
    x0: float
    z0: float
    res: float


@dataclass
class Town:
    """Everything the renderer needs besides the camera."""

    streets: list[np.ndarray]
    buildings: list[Building]
    vehicles: list[Vehicle]
    ground: GroundMap
    camera_height: float = CAMERA_HEIGHT
    seed: int = 0
    extra: dict = field(default_factory=dict)
    signs: list[Vehicle] = field(default_factory=list)  # static objects (cls "stop sign"), ids after vehicles

    @property
    def objects(self) -> list[Vehicle]:
        """Everything drawn as a 3-D model: parked vehicles, then signs."""
        return [*self.vehicles, *self.signs]


class TownError(ValueError):
    """The town cannot be generated from the given route or parameters."""


def _densify(poly: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a polyline every ``step`` m; returns points (K, 2) and unit tangents (K, 2)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    arc = np.concatenate(([0.0], np.cumsum(seg)))
    s = np.arange(0.0, arc[-1] + 1e-9, step)
    if len(s) < 2:  # a piece shorter than one step: keep both ends (np.gradient needs two samples)
        s = np.array([0.0, arc[-1]])
    pts = np.stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])], axis=1)
    tan = np.gradient(pts, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-9)
    return pts, tan


class _Grid:
    """A coarse occupancy raster over the town for overlap tests (cells of ``res`` metres)."""

    def __init__(self, x0: float, z0: float, w: int, h: int, res: float):
        self.x0, self.z0, self.res = x0, z0, res
        self.cells = np.zeros((h, w), np.uint8)

    def px(self, pts: np.ndarray) -> np.ndarray:
        return np.round((pts - (self.x0, self.z0)) / self.res * 16).astype(np.int32)  # 4 fractional bits

    def draw_polyline(self, poly: np.ndarray, half_width: float) -> None:
        thickness = max(int(round(2 * half_width / self.res)), 1)
        cv2.polylines(
            self.cells, [self.px(poly)], False, 1, thickness=thickness, lineType=cv2.LINE_8, shift=4
        )

    def polygon_mask(self, poly: np.ndarray) -> tuple[tuple[slice, slice], np.ndarray] | None:
        p = (poly - (self.x0, self.z0)) / self.res
        c0, r0 = np.floor(p.min(axis=0)).astype(int) - 1
        c1, r1 = np.ceil(p.max(axis=0)).astype(int) + 2
        if c0 < 0 or r0 < 0 or c1 > self.cells.shape[1] or r1 > self.cells.shape[0]:
            return None
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.fillConvexPoly(mask, np.round((p - (c0, r0)) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        return (slice(r0, r1), slice(c0, c1)), mask

    def free(self, poly: np.ndarray) -> bool:
        got = self.polygon_mask(poly)
        if got is None:
            return False
        sl, mask = got
        return not np.any(self.cells[sl] & mask)

    def occupy(self, poly: np.ndarray) -> None:
        got = self.polygon_mask(poly)
        if got is not None:
            sl, mask = got
            self.cells[sl] |= mask


def town_bounds(route: Route, margin: float = 35.0) -> tuple[float, float, float, float]:
    """(x_min, z_min, x_max, z_max) covering the streets and the camera path plus ``margin`` metres."""
    pts = np.concatenate([*route.streets, route.positions])
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def place_buildings(route: Route, rng: np.random.Generator, grid_res: float = 0.25) -> list[Building]:
    """Rectangular buildings along both sides of every street, not covering streets, pavements or the path."""
    x_min, z_min, x_max, z_max = town_bounds(route)
    grid = _Grid(
        x_min, z_min, int((x_max - x_min) / grid_res) + 1, int((z_max - z_min) / grid_res) + 1, grid_res
    )
    for street in route.streets:
        grid.draw_polyline(street, ROAD_HALF + SIDEWALK - 0.05)
    grid.draw_polyline(route.positions, 4.0)
    buildings: list[Building] = []
    for street in route.streets:
        pts, tan = _densify(street, 0.5)
        # Extend past both ends so corner lots get filled (the corridor test rejects what overlaps).
        ext = np.arange(1, 41)[:, None] * 0.5
        pts = np.concatenate([pts[0] - ext[::-1] * tan[0], pts, pts[-1] + ext * tan[-1]])
        tan = np.concatenate([np.repeat(tan[:1], 40, 0), tan, np.repeat(tan[-1:], 40, 0)])
        for side in (1.0, -1.0):
            i = 0
            while i < len(pts):
                t = tan[i]
                n = side * np.array([t[1], -t[0]])  # right-hand normal for side +1
                width, depth = rng.uniform(7.0, 20.0), rng.uniform(6.0, 12.0)
                setback = 0.0 if rng.random() < 0.7 else rng.uniform(0.3, 1.5)
                placed = False
                for shrink in (1.0, 0.7, 0.45):
                    w, d = width * shrink, depth * shrink
                    front = pts[i] + n * (ROAD_HALF + SIDEWALK + setback)
                    foot = np.array([front, front + t * w, front + t * w + n * d, front + n * d])
                    if w >= 4.0 and d >= 4.0 and grid.free(foot):
                        grid.occupy(foot)
                        buildings.append(
                            Building(
                                id=len(buildings),
                                footprint=foot,
                                height=float(rng.uniform(6.0, 22.0)),
                                seed=int(rng.integers(0, 2**31 - 1)),
                            )
                        )
                        i += int(w / 0.5) + (0 if rng.random() < 0.85 else int(rng.uniform(1.0, 3.0) / 0.5))
                        placed = True
                        break
                if not placed:
                    i += 1
    return buildings


def _intersection_zones(streets: list[np.ndarray], grid: _Grid, half: float) -> np.ndarray:
    """Raster (grid cells) where two or more street corridors of ``half`` m overlap: the junctions."""
    count = np.zeros_like(grid.cells, dtype=np.uint8)
    for street in streets:
        one = np.zeros_like(grid.cells)
        thickness = max(int(round(2 * half / grid.res)), 1)
        cv2.polylines(one, [grid.px(street)], False, 1, thickness=thickness, shift=4)
        count += one
    return count >= 2


def place_vehicles(
    route: Route,
    rng: np.random.Generator,
    count: int | None,
    truck_share: float = 0.12,
    density: float = 0.55,
    ground_y: float = CAMERA_HEIGHT,
) -> list[Vehicle]:
    """Parked cars and box trucks in the parking lanes of every street, away from junctions and the path.

    ``count``: exact number wanted (capped by the free kerb space); None picks ``density`` of the free slots.
    """
    x_min, z_min, x_max, z_max = town_bounds(route)
    res = 0.5
    grid = _Grid(x_min, z_min, int((x_max - x_min) / res) + 1, int((z_max - z_min) / res) + 1, res)
    junction = _intersection_zones(route.streets, grid, ROAD_HALF + 4.0)
    path = route.positions
    park_offset = (LANE_WIDTH + ROAD_HALF) / 2.0
    slots: list[tuple[str, np.ndarray, float, tuple[float, float, float]]] = []
    for street in route.streets:
        pts, tan = _densify(street, 0.25)
        arc = np.arange(len(pts)) * 0.25
        for side in (1.0, -1.0):
            s = rng.uniform(0.5, 3.0)
            while s < arc[-1] - 3.0:
                is_truck = rng.random() < truck_share
                length = rng.uniform(6.0, 7.5) if is_truck else rng.uniform(3.9, 4.8)
                width = rng.uniform(2.3, 2.5) if is_truck else rng.uniform(1.7, 1.9)
                height = rng.uniform(3.0, 3.6) if is_truck else rng.uniform(1.38, 1.52)
                k = int(min((s + length / 2) / 0.25, len(pts) - 1))
                t = tan[k]
                n = side * np.array([t[1], -t[0]])
                centre = pts[k] + n * park_offset
                cell = np.round((centre - (grid.x0, grid.z0)) / res).astype(int)
                near_path = np.min(np.linalg.norm(path - centre, axis=1)) < width / 2 + 1.3
                if not junction[cell[1], cell[0]] and not near_path:
                    # Parked along the kerb, in the direction of traffic on that side (+ small jitter).
                    yaw = float(np.arctan2(t[0], t[1]) + (0.0 if side > 0 else np.pi) + rng.normal(0, 0.03))
                    slots.append(("truck" if is_truck else "car", centre, yaw, (length, width, height)))
                s += length + rng.uniform(1.5, 4.5)
    if count is None:
        count = int(round(density * len(slots)))
    chosen = sorted(rng.choice(len(slots), size=min(count, len(slots)), replace=False)) if slots else []
    vehicles = []
    for vid, idx in enumerate(chosen):
        cls, centre, yaw, size = slots[idx]
        shade = int(rng.choice([rng.uniform(25, 70), rng.uniform(90, 170), rng.uniform(190, 240)]))
        vehicles.append(
            Vehicle(
                id=vid,
                cls=cls,
                position=(float(centre[0]), ground_y, float(centre[1])),
                yaw=yaw,
                size=tuple(float(v) for v in size),
                shade=shade,
                seed=int(rng.integers(0, 2**31 - 1)),
            )
        )
    return vehicles


SIGN_KERB_OFFSET = 0.6  # m from the kerb onto the pavement
SIGN_BEFORE_JUNCTION = 1.0  # m before the junction zone (the zone reaches 4 m past the crossing kerb)


def place_stop_signs(route: Route, rng: np.random.Generator, first_id: int, share: float = 0.5,
                     grid_res: float = 0.5, ground_y: float = CAMERA_HEIGHT) -> list[Vehicle]:
    """Stop signs on the right-hand pavement where a street enters a junction, facing the traffic.

    Each street end at a junction (in each driving direction) gets a sign with probability ``share``; each
    sign is two objects, its plate (cls "stop sign") and its pole ("sign pole", never in the truth). Ids run
    from ``first_id`` so they never collide with the vehicles'.
    """
    x_min, z_min, x_max, z_max = town_bounds(route)
    grid = _Grid(x_min, z_min, int((x_max - x_min) / grid_res) + 1, int((z_max - z_min) / grid_res) + 1, grid_res)
    junction = _intersection_zones(route.streets, grid, ROAD_HALF + 4.0)
    signs: list[Vehicle] = []
    for street in route.streets:
        pts, tan = _densify(street, 0.25)
        cells = np.round((pts - (grid.x0, grid.z0)) / grid_res).astype(int)
        inside = junction[cells[:, 1].clip(0, junction.shape[0] - 1), cells[:, 0].clip(0, junction.shape[1] - 1)]
        back = int(round(SIGN_BEFORE_JUNCTION / 0.25))
        for k in range(1, len(pts)):
            for side, entering, at in ((1.0, not inside[k - 1] and inside[k], k - 1 - back),
                                       (-1.0, inside[k - 1] and not inside[k], k + back)):
                if not entering or not 0 <= at < len(pts) or rng.random() >= share:
                    continue
                t = tan[at]
                n = side * np.array([t[1], -t[0]])
                centre = pts[at] + n * (ROAD_HALF + SIGN_KERB_OFFSET)
                facing = -t if side > 0 else t  # towards the traffic that drives up to the junction
                where = (float(centre[0]), ground_y, float(centre[1]))
                yaw = float(np.arctan2(facing[0], facing[1]))
                seed = int(rng.integers(0, 2**31 - 1))
                for cls, size in (("stop sign", (0.05, 0.8, 2.5)), ("sign pole", (0.06, 0.07, 1.9))):
                    signs.append(Vehicle(first_id + len(signs), cls, where, yaw, size, 0, seed))
    return signs


def _dashes(poly: np.ndarray, on: float, off: float) -> list[np.ndarray]:
    """Split a polyline into dash segments ``on`` m long separated by ``off`` m gaps."""
    pts, _ = _densify(poly, 0.25)
    period = int((on + off) / 0.25)
    n_on = int(on / 0.25)
    return [pts[i : i + n_on + 1] for i in range(0, len(pts) - n_on, period)]


def _offset(poly: np.ndarray, dist: float) -> np.ndarray:
    """Polyline shifted ``dist`` m to its right (negative: left)."""
    pts, tan = _densify(poly, 0.5)
    return pts + dist * np.stack([tan[:, 1], -tan[:, 0]], axis=1)


def paint_ground(
    route: Route, rng: np.random.Generator, res: float | None = None, max_pixels: int = 24_000_000
) -> GroundMap:
    """Top-down ground texture: yards, pavements with kerbs, asphalt with lane markings and cracks.

    ``res`` m/px (default 0.04, coarsened so the map stays under ``max_pixels``).
    """
    x_min, z_min, x_max, z_max = town_bounds(route)
    if res is None:
        res = max(0.04, np.sqrt((x_max - x_min) * (z_max - z_min) / max_pixels))
    w, h = int((x_max - x_min) / res) + 1, int((z_max - z_min) / res) + 1
    if w * h > 4 * max_pixels:
        raise TownError(f"ground map {w}x{h} px at {res} m/px is too large")
    ppm = 1.0 / res
    grid = _Grid(x_min, z_min, w, h, res)
    shape = (h, w)

    def corridor(half: float) -> np.ndarray:
        m = np.zeros(shape, np.uint8)
        for st in route.streets:
            cv2.polylines(m, [grid.px(st)], False, 1, thickness=max(int(2 * half * ppm), 1), shift=4)
        return m.astype(bool)

    # One unit-sigma grain field shared by the layers (they never overlap after masking): one randn.
    grain = textures.gaussian_noise(shape, 1.0, rng)
    img = textures.open_ground(shape, ppm, rng, grain)
    walk = corridor(ROAD_HALF + SIDEWALK)
    img[walk] = textures.paving(shape, ppm, rng, grain)[walk]
    kerb = corridor(ROAD_HALF + 0.18)
    img[kerb] = 165 + 6 * grain[kerb]
    road = corridor(ROAD_HALF)
    img[road] = textures.asphalt(shape, ppm, rng, grain)[road]
    junction = _intersection_zones(route.streets, grid, ROAD_HALF + 1.0)
    marks = np.zeros(shape, np.uint8)
    for st in route.streets:
        for dash in _dashes(st, 3.0, 6.0):
            cv2.polylines(marks, [grid.px(dash)], False, 1, thickness=max(int(0.13 * ppm), 1), shift=4)
        for side in (-1.0, 1.0):
            edge = _offset(st, side * LANE_WIDTH)
            cv2.polylines(marks, [grid.px(edge)], False, 1, thickness=max(int(0.1 * ppm), 1), shift=4)
    marks = marks.astype(bool) & ~junction & road
    img[marks] = 205 + 8 * grain[marks]
    # Cracks and tar seams: random walks, unique per place (useful corners for tracking near the car).
    n_cracks = int(road.sum() * res * res / 6.0)
    road_idx = np.flatnonzero(road)
    if road_idx.size:
        starts = rng.choice(road_idx, size=min(n_cracks, road_idx.size))
        for st in starts:
            r, c = divmod(int(st), w)
            steps = rng.normal(0, 1.0, (int(rng.integers(4, 14)), 2)) * ppm * 0.35
            pts = np.round(np.cumsum(np.vstack([[c, r], steps]), axis=0)).astype(np.int32)
            cv2.polylines(img, [pts], False, float(rng.uniform(35, 60)), thickness=max(int(0.03 * ppm), 1))
    # Manhole covers.
    for st in route.streets:
        pts, _ = _densify(st, 17.0)
        for p in pts[1:]:
            if rng.random() < 0.5:
                q = grid.px(p[None])[0] // 16
                cv2.circle(img, (int(q[0]), int(q[1])), int(0.35 * ppm), float(rng.uniform(40, 70)), -1)
    img = textures.to_u8(img)
    return GroundMap(image=img, x0=x_min, z0=z_min, res=float(res))


def generate_town(
    route: Route,
    seed: int = 0,
    vehicles: int | None = None,
    density: float = 0.55,
    truck_share: float = 0.12,
    stop_signs: float = 0.5,
    camera_height: float = CAMERA_HEIGHT,
) -> Town:
    """Build the town for ``route`` from ``seed``: ground map, buildings, ``vehicles`` parked vehicles and
    stop signs (``stop_signs``: share of junction entries that get one, see :func:`place_stop_signs`).
    ``camera_height``: metres from the camera down to the road (the ground plane ``y = camera_height``).

    ``density``: share of the free kerb slots that get a vehicle when ``vehicles`` is None;
    ``truck_share``: probability that a slot is sized for a truck. Each part draws from its own generator
    so, e.g., changing the vehicle count keeps the buildings.
    """
    if vehicles is not None and vehicles < 0:
        raise TownError(f"vehicle count must be >= 0, got {vehicles}")
    if not 0.0 <= density <= 1.0 or not 0.0 <= truck_share <= 1.0:
        raise TownError(f"density and truck_share must be in [0, 1], got {density} and {truck_share}")
    ss = np.random.SeedSequence(seed)
    g_build, g_veh, g_ground, g_sign = (np.random.default_rng(s) for s in ss.spawn(4))
    if not 0.1 <= camera_height <= 20.0:
        raise TownError(f"camera_height must be within [0.1, 20] m, got {camera_height}")
    parked = place_vehicles(route, g_veh, vehicles, truck_share=truck_share, density=density,
                            ground_y=camera_height)
    return Town(
        streets=route.streets,
        buildings=place_buildings(route, g_build),
        vehicles=parked,
        ground=paint_ground(route, g_ground),
        camera_height=camera_height,
        seed=seed,
        signs=place_stop_signs(route, g_sign, first_id=len(parked), share=stop_signs, ground_y=camera_height),
    )
