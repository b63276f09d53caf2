"""The planner's map: the keyframe graph, its place layer and landmarks, the objectives, the stored state.

The front door: :class:`MapGraph` (keyframes and the edges between them, with one cost per objective),
its settings, and the objectives (:mod:`services.planner.map.objectives`, where a new one is declared).
Front-door names are imported on first use.
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "GraphSettings": "services.planner.map.graph",
    "MapEdge": "services.planner.map.graph",
    "MapGraph": "services.planner.map.graph",
    "MapKeyframe": "services.planner.map.graph",
    "UnknownObjectiveError": "services.planner.map.graph",
    "DISTANCE": "services.planner.map.objectives",
    "EdgeFacts": "services.planner.map.objectives",
    "Objective": "services.planner.map.objectives",
    "objectives_for": "services.planner.map.objectives",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
