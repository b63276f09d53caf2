"""The slam service: stereo visual SLAM (front end ``system.py``, back end ``backend.py``) and its
thin service (``service.py``). Front-door names are imported on first use (gtsam loads only when asked).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "SlamSystem": "services.slam.system",
    "run_sequence": "services.slam.system",
    "absolute_trajectory_error": "services.slam.evaluation",
    "AteResult": "services.slam.evaluation",
    "LiveSlam": "services.slam.live",
    "main": "services.slam.service",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
