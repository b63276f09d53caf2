"""The camera-source readers, one small module each (the seam they plug into: shared/camera_source.py).

``detect.open_source(path)`` tells the kind of a path and opens it: a KITTI odometry sequence folder
(``kitti.py``), an EuRoC ASL folder (``euroc.py``) or a rosbag2 folder (``rosbag.py``).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "open_source": "shared.sources.detect",
    "source_kind": "shared.sources.detect",
    "source_from_args": "shared.sources.detect",
    "add_source_arguments": "shared.sources.options",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
