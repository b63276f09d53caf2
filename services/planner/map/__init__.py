"""The planner's map: the keyframe graph, its place layer and landmarks, the objectives, the stored state.

The front door: :class:`MapGraph` (keyframes and the edges between them, with one cost per objective),
its settings, and the objectives (:mod:`services.planner.map.objectives`, where a new one is declared).
"""

from services.planner.map.graph import GraphSettings, MapEdge, MapGraph, MapKeyframe, UnknownObjectiveError
from services.planner.map.objectives import DISTANCE, EdgeFacts, Objective, objectives_for

__all__ = [
    "DISTANCE",
    "EdgeFacts",
    "GraphSettings",
    "MapEdge",
    "MapGraph",
    "MapKeyframe",
    "Objective",
    "UnknownObjectiveError",
    "objectives_for",
]
