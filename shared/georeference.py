"""The map-to-WGS84 transform, fitted by least squares to keyframe positions and GNSS fixes.

Stereo SLAM is metric, so the map and the ground differ by a rotation about the vertical and a
translation: a :class:`shared.geodesy.Datum` (where the first camera stood, and its heading). The fit
works in the ground plane: the fixes become East/North metres in the tangent plane at the first fix
(exact WGS84, shared/geodesy.py), the keyframes give ``(x, z)``, and the rigid 2-D transform that
minimises the weighted squared distances has a closed form (Kabsch/Umeyama without scale, in 2-D the
angle is one ``atan2``). Height is the weighted mean offset between the fixes' altitude and the
keyframes' height (``-y``).

Pairs come from :func:`fixes_at`: each keyframe time gets the fix interpolated linearly between the two
fixes around it, and a keyframe with no fix within ``max_gap`` seconds on both sides gets none (a GNSS
outage does not pull the fit). A fit needs at least :data:`MIN_PAIRS` pairs spread over at least
:data:`MIN_SPAN_M` metres: over a shorter stretch the heading is not determined by a GNSS fix's
metre-level noise.

Used by the planner (services/planner/map/gnss.py) and the GPS bench (bench/bench_gps.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geodesy import Datum, enu_to_geodetic, geodetic_to_enu

MIN_PAIRS = 3
MIN_SPAN_M = 10.0  # a 1 m fix error over 10 m is at most ~6 degrees of heading
MAX_FIX_GAP_S = 1.0


@dataclass(frozen=True)
class Georeference:
    """A fitted datum and how well it fits: RMS and largest horizontal residual (m), pairs, span (m)."""

    datum: Datum
    rms_m: float
    max_m: float
    pairs: int
    span_m: float

    def as_json(self) -> dict:
        d = self.datum
        return {"latitude": d.latitude, "longitude": d.longitude, "heading": d.heading, "height": d.height,
                "rms_m": round(self.rms_m, 3), "max_m": round(self.max_m, 3), "pairs": self.pairs,
                "span_m": round(self.span_m, 1)}


def fit_rigid_2d(source: np.ndarray, target: np.ndarray,
                 weights: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
    """Angle ``h`` and translation ``t`` minimising ``sum w |R(h) s + t - q|^2``, and the residual norms.

    ``R(h) = [[cos h, sin h], [-sin h, cos h]]``: the map's ``(x, z)`` to ``(east, north)`` for a camera
    heading ``h`` clockwise from north (shared/geodesy.py ``map_to_enu``).

    >>> s = np.array([[0.0, 0.0], [0.0, 10.0], [2.0, 20.0]])
    >>> q = np.array([[5.0, 1.0], [15.0, 1.0], [25.0, -1.0]])  # the same points, the camera facing east
    >>> h, t, r = fit_rigid_2d(s, q)
    >>> round(math.degrees(h), 6), [round(float(v), 6) for v in t], round(float(r.max()), 6)
    (90.0, [5.0, 1.0], 0.0)
    """
    s, q = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    w = np.ones(len(s)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    s0, q0 = w @ s, w @ q
    ds, dq = s - s0, q - q0
    cos_term = w @ (dq[:, 0] * ds[:, 0] + dq[:, 1] * ds[:, 1])
    sin_term = w @ (dq[:, 0] * ds[:, 1] - dq[:, 1] * ds[:, 0])
    h = math.atan2(sin_term, cos_term)
    rotation = np.array([[math.cos(h), math.sin(h)], [-math.sin(h), math.cos(h)]])
    t = q0 - rotation @ s0
    residuals = np.linalg.norm(s @ rotation.T + t - q, axis=1)
    return h, t, residuals


def fit_georeference(map_points: np.ndarray, latitude: np.ndarray, longitude: np.ndarray, altitude: np.ndarray,
                     weights: np.ndarray | None = None) -> Georeference | None:
    """The datum that best puts ``map_points`` (N, 3) on the fixes; None when too few or too close together.

    >>> from shared.geodesy import map_to_lonlat
    >>> truth = Datum(49.011, 8.424, 30.0, 112.0)
    >>> points = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, 20.0], [3.0, 0.0, 40.0], [8.0, -0.2, 60.0]])
    >>> lon, lat = map_to_lonlat(points, truth).T
    >>> fit = fit_georeference(points, lat, lon, 112.0 - points[:, 1])
    >>> round(fit.datum.heading, 6), round(fit.datum.latitude, 9), round(fit.datum.longitude, 9), fit.pairs
    (30.0, 49.011, 8.424, 4)
    >>> fit.rms_m < 1e-3, round(fit.datum.height, 3)
    (True, 112.0)
    >>> fit_georeference(points[:2], lat[:2], lon[:2], lat[:2] * 0) is None  # too few pairs
    True
    """
    points = np.asarray(map_points, dtype=np.float64).reshape(-1, 3)
    lat, lon, alt = (np.asarray(v, dtype=np.float64).reshape(-1) for v in (latitude, longitude, altitude))
    if len(points) < MIN_PAIRS or not len(points) == len(lat) == len(lon) == len(alt):
        return None
    ground = points[:, [0, 2]]
    span = float(np.linalg.norm(ground.max(axis=0) - ground.min(axis=0)))
    if span < MIN_SPAN_M:
        return None
    reference = Datum(float(lat[0]), float(lon[0]), 0.0, float(alt[0]))
    enu = geodetic_to_enu(lat, lon, alt, reference)
    h, t, residuals = fit_rigid_2d(ground, enu[:, :2], weights)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=np.float64)
    up = float(w @ (enu[:, 2] + points[:, 1]) / w.sum())  # map y points down
    origin_lat, origin_lon, origin_height = enu_to_geodetic(np.array([[t[0], t[1], up]]), reference)
    datum = Datum(float(origin_lat[0]), float(origin_lon[0]), math.degrees(h) % 360.0, float(origin_height[0]))
    return Georeference(datum, float(np.sqrt(np.mean(residuals ** 2))), float(residuals.max()), len(points), span)


def fixes_at(times: np.ndarray, fix_times: np.ndarray, fix_values: np.ndarray,
             max_gap: float = MAX_FIX_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """The fixes interpolated at ``times``: (mask of the times that have one, (M, K) values there).

    ``fix_times`` must be increasing. A time outside the fixes, or between two fixes more than
    ``max_gap`` seconds apart, has none.

    >>> times, values = np.array([0.0, 1.0, 2.0, 5.0]), np.array([[0.0], [10.0], [30.0], [60.0]])
    >>> ok, at = fixes_at(np.array([0.5, 1.5, 2.0, 3.0, 9.0]), times, values)
    >>> ok.tolist(), at[:, 0].tolist()
    ([True, True, True, False, False], [5.0, 20.0, 30.0])
    """
    times = np.asarray(times, dtype=np.float64)
    fix_times = np.asarray(fix_times, dtype=np.float64)
    fix_values = np.asarray(fix_values, dtype=np.float64).reshape(len(fix_times), -1)
    if len(fix_times) < 2:
        return np.zeros(len(times), dtype=bool), np.empty((0, fix_values.shape[1]))
    after = np.clip(np.searchsorted(fix_times, times), 1, len(fix_times) - 1)
    before = after - 1
    t0, t1 = fix_times[before], fix_times[after]
    on_a_fix = (times == t0) | (times == t1)  # a fix right at the time counts even beside an outage
    ok = (times >= fix_times[0]) & (times <= fix_times[-1]) & ((t1 - t0 <= max_gap) | on_a_fix)
    fraction = ((times - t0) / np.where(t1 > t0, t1 - t0, 1.0))[:, None]
    values = fix_values[before] + fraction * (fix_values[after] - fix_values[before])
    return ok, values[ok]


__all__ = ["MAX_FIX_GAP_S", "MIN_PAIRS", "MIN_SPAN_M", "Georeference", "fit_georeference", "fit_rigid_2d",
           "fixes_at"]
