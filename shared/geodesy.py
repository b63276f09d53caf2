"""Between MOPP map metres and WGS84 longitude/latitude, given a datum for the first camera.

The map frame is the first camera's (KITTI convention: x right, y down, z forward, metres). A datum
says where that camera stood and which way it looked: latitude and longitude (degrees, WGS84), the
heading of its optical axis (degrees clockwise from true north) and optionally its ellipsoidal height.

Conversion, exact on the WGS84 ellipsoid (no flat-earth approximation, no dependency):

1. map -> local East-North-Up at the datum: ``E = x cos h + z sin h``, ``N = -x sin h + z cos h``,
   ``U = -y``;
2. ENU -> ECEF by the rotation of the local tangent plane at the datum;
3. ECEF -> geodetic latitude, longitude, height by Bowring's iteration (converges to < 1 mm within
   5 iterations for points near the surface).

The inverse (geodetic -> ENU at a datum, :func:`geodetic_to_enu`) is what shared/georeference.py fits
a datum with. :func:`kitti_mercator` is the KITTI raw devkit's local projection, for comparisons with
its published figures.

It lives in ``shared/`` because the planner service learns the datum from GNSS fixes and services may
not import ``mopp``.

References: B. R. Bowring, "Transformation from spatial to geographical coordinates", Survey Review 23
(1976); NIMA TR8350.2 (WGS84 constants); J. Sanz Subirana et al., "Transformations between ECEF and
ENU coordinates", ESA Navipedia.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)  # first eccentricity squared
WGS84_B = WGS84_A * (1 - WGS84_F)


class DatumError(ValueError):
    """A datum that cannot be parsed or lies outside valid coordinates."""


@dataclass(frozen=True)
class Datum:
    """Where the first camera stood (degrees, WGS84) and its heading (degrees clockwise from north)."""

    latitude: float
    longitude: float
    heading: float = 0.0
    height: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Datum:
        """``"LAT,LON[,HEADING[,HEIGHT]]"`` in degrees (and metres), e.g. ``48.137,11.575,90``."""
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise DatumError(f"datum must be LAT,LON[,HEADING[,HEIGHT]] in degrees, got {text[:60]!r}") from None
        if not 2 <= len(values) <= 4 or not all(math.isfinite(v) for v in values):
            raise DatumError(f"datum must be LAT,LON[,HEADING[,HEIGHT]] in degrees, got {text[:60]!r}")
        datum = cls(*values)
        if not -90 <= datum.latitude <= 90 or not -180 <= datum.longitude <= 180:
            raise DatumError(f"datum latitude must be in [-90, 90] and longitude in [-180, 180], got {text[:60]!r}")
        return datum


def map_to_enu(points: np.ndarray, heading_deg: float) -> np.ndarray:
    """(N, 3) map points (camera x right, y down, z forward) -> (N, 3) East, North, Up at the datum."""
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    h = math.radians(heading_deg)
    east = p[:, 0] * math.cos(h) + p[:, 2] * math.sin(h)
    north = -p[:, 0] * math.sin(h) + p[:, 2] * math.cos(h)
    return np.column_stack([east, north, -p[:, 1]])


def geodetic_to_ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, height: np.ndarray) -> np.ndarray:
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.column_stack([(n + height) * np.cos(lat) * np.cos(lon), (n + height) * np.cos(lat) * np.sin(lon),
                            (n * (1 - WGS84_E2) + height) * np.sin(lat)])


def ecef_to_geodetic(ecef: np.ndarray, iterations: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) ECEF metres -> latitude, longitude (degrees) and ellipsoidal height (m), Bowring's method."""
    x, y, z = np.atleast_2d(ecef).T
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - WGS84_E2))
    for _ in range(iterations):
        n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
        height = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1 - WGS84_E2 * n / (n + height)))
    n = WGS84_A / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    height = p / np.maximum(np.cos(lat), 1e-12) - n
    return np.degrees(lat), np.degrees(lon), height


def _enu_rotation(datum: Datum) -> np.ndarray:
    lat0, lon0 = math.radians(datum.latitude), math.radians(datum.longitude)
    # Columns: the East, North and Up unit vectors of the tangent plane, in ECEF.
    return np.array([
        [-math.sin(lon0), -math.sin(lat0) * math.cos(lon0), math.cos(lat0) * math.cos(lon0)],
        [math.cos(lon0), -math.sin(lat0) * math.sin(lon0), math.cos(lat0) * math.sin(lon0)],
        [0.0, math.cos(lat0), math.sin(lat0)],
    ])


def geodetic_to_enu(lat_deg, lon_deg, height, datum: Datum) -> np.ndarray:
    """Latitude, longitude (degrees) and height (m) -> (N, 3) East, North, Up metres at ``datum``.

    >>> origin = Datum(49.0, 8.4)
    >>> enu = geodetic_to_enu([49.0, 49.001], [8.4, 8.4], [0.0, 0.0], origin)
    >>> [round(abs(float(v)), 1) for v in enu[1]]  # 0.001 degree of latitude is about 111 m north here
    [0.0, 111.2, 0.0]
    """
    lat, lon, h = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (lat_deg, lon_deg, height))
    origin = geodetic_to_ecef(np.array([datum.latitude]), np.array([datum.longitude]), np.array([datum.height]))
    return (geodetic_to_ecef(lat, lon, h) - origin) @ _enu_rotation(datum)


def kitti_mercator(lat_deg, lon_deg, lat0_deg: float) -> np.ndarray:
    """(N, 2) x east, y north metres by the KITTI raw devkit's Mercator (``latToScale``, ``latlonToMercator``).

    ``scale = cos(lat0)``, ``x = scale R lon pi/180``, ``y = scale R ln(tan((90 + lat) pi/360))`` with
    ``R = 6378137`` (Geiger et al., IJRR 2013, devkit ``convertOxtsToPose``). Differences of these are
    local metres within about 0.1 % over a few kilometres.

    >>> xy = kitti_mercator([49.0, 49.0], [8.4, 8.401], 49.0)
    >>> round(float(xy[1, 0] - xy[0, 0]), 2)  # 0.001 degree of longitude at 49 N
    73.03
    """
    lat = np.atleast_1d(np.asarray(lat_deg, dtype=np.float64))
    lon = np.atleast_1d(np.asarray(lon_deg, dtype=np.float64))
    scale = math.cos(math.radians(lat0_deg))
    x = scale * WGS84_A * np.radians(lon)
    y = scale * WGS84_A * np.log(np.tan(np.radians(90.0 + lat) / 2.0))
    return np.column_stack([x, y])


def enu_to_geodetic(enu: np.ndarray, datum: Datum) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    origin = geodetic_to_ecef(np.array([datum.latitude]), np.array([datum.longitude]), np.array([datum.height]))
    return ecef_to_geodetic(origin + np.atleast_2d(enu) @ _enu_rotation(datum).T)


def map_to_lonlat(points: np.ndarray, datum: Datum) -> np.ndarray:
    """(N, 3) map points -> (N, 2) [longitude, latitude] in degrees, the GeoJSON (RFC 7946) order."""
    lat, lon, _ = enu_to_geodetic(map_to_enu(points, datum.heading), datum)
    return np.column_stack([lon, lat])


def latlon_to_map_xz(lat_deg: float, lon_deg: float, datum: Datum) -> tuple[float, float]:
    """A latitude/longitude -> the map's ground coordinates ``(x, z)`` (metres) under ``datum``.

    >>> datum = Datum(49.0, 8.4, 90.0)  # the first camera looked east
    >>> lon, lat = map_to_lonlat(np.array([[3.0, 0.0, 40.0]]), datum)[0]
    >>> [round(v, 3) for v in latlon_to_map_xz(lat, lon, datum)]
    [3.0, 40.0]
    """
    east, north, _ = geodetic_to_enu([lat_deg], [lon_deg], [datum.height], datum)[0]
    h = math.radians(datum.heading)  # the inverse rotation of map_to_enu
    return float(east * math.cos(h) - north * math.sin(h)), float(east * math.sin(h) + north * math.cos(h))
