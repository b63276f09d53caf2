"""The live ROS 2 stereo camera source: two image topics and their camera_info over rmw_zenoh (docs/sources.md).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "StereoPairer": "services.ros2cam.pairing",
    "main": "services.ros2cam.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
