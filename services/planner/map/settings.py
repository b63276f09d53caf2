"""How the planner adds edges the camera never drove along: the map's settings, light to import (the
planner's ``--help`` shows their defaults without loading the map code)."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_CLASSES = ("car", "truck")


@dataclass
class GraphSettings:
    """How the planner adds edges the camera never drove along (services/planner/map/graph.py)."""

    proximity: bool = True
    proximity_radius: float = 4.0
    proximity_min_separation: float = 30.0
    closest_to_last: bool = False
    classes: tuple[str, ...] = DEFAULT_CLASSES
