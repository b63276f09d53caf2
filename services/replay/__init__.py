"""The replay service: a recorded camera source (KITTI folder, EuRoC, ROS 2 bag) published on the bus,
paced like the camera (the source protocol itself: shared/camera_source.py).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "verify_images": "services.replay.pacing",
    "main": "services.replay.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
