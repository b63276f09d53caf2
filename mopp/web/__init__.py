"""``mopp web``: a live page of the map, the services and Pareto plans (see server.py)."""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "LiveView": "mopp.web.server",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
