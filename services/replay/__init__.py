"""The replay service: a KITTI-layout stereo sequence published on the bus, paced like the camera.
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "schedule": "services.replay.pacing",
    "main": "services.replay.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
