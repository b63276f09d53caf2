"""Colours shared by every view of a map: the web page, Foxglove, ROS 2 markers and the GeoJSON export.

Only routes are coloured, from the Okabe-Ito palette without yellow and black (safe for the common forms of
colour blindness); everything else is grey and told apart by shape, so that route 2 never looks like a car or
the goal. ``mopp/web/static/app.js`` holds the same route list (a test keeps the two equal).

>>> ROUTE_COLOURS[0], route_rgb(0)
('#0072B2', (0.0, 0.447, 0.698))
"""

from __future__ import annotations

ROUTE_COLOURS = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00")

# Landmarks: dark grey for cars, mid grey for trucks (the page draws them as squares and triangles).
LANDMARK_RGB = {"car": (0.25, 0.25, 0.25), "truck": (0.55, 0.55, 0.55)}
PLACE_RGB = (0.6, 0.6, 0.6)
SEGMENT_RGB = (0.78, 0.78, 0.78)


def route_colour(rank: int) -> str:
    """The hex colour of the route at 0-based ``rank`` (the palette repeats past its length)."""
    return ROUTE_COLOURS[rank % len(ROUTE_COLOURS)]


def route_rgb(rank: int) -> tuple[float, float, float]:
    """:func:`route_colour` as RGB in 0..1, rounded to 3 digits."""
    text = route_colour(rank)
    return tuple(round(int(text[i:i + 2], 16) / 255, 3) for i in (1, 3, 5))  # type: ignore[return-value]


def landmark_rgb(kind: object) -> tuple[float, float, float]:
    """The grey of a landmark class (a class without its own grey gets the car's)."""
    return LANDMARK_RGB.get(str(kind), LANDMARK_RGB["car"])
