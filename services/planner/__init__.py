"""The planner service: the map from SLAM's keyframes and the detector's counts, and exact Pareto
plans over it (docs/planner-search.md). Front-door names are imported on first use.
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "PlannerState": "services.planner.map.state",
    "main": "services.planner.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
