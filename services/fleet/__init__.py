"""The fleet service: several vehicles' maps merged into one (docs/fleet.md). Pure merge core (descriptors,
recognition, verification, fragments, merged_graph, republish) and a thin service (``service.py``).
Front-door names are imported on first use (gtsam loads only when asked)."""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "merge": "services.fleet.merged_graph",
    "VehicleTrack": "services.fleet.merged_graph",
    "PlaceIndex": "services.fleet.recognition",
    "InterLoop": "services.fleet.verification",
    "main": "services.fleet.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
