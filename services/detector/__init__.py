"""The detector service: YOLOX-Nano vehicle detection (``detect.py``), box tracking
(``box_tracking.py``), per-edge counting (``counting.py``) and the thin service (``service.py``).
Front-door names are imported on first use (torch loads only when asked).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "Detector": "services.detector.detect",
    "load_detector": "services.detector.state",
    "ByteTracker": "services.detector.box_tracking",
    "EdgeCounter": "services.detector.counting",
    "locate": "services.detector.sightings",
    "main": "services.detector.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
