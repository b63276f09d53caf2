"""The camera-source readers, one small module each (the seam they plug into: shared/camera_source.py).

``detect.open_source(path)`` tells the kind of a path and opens it: a KITTI odometry sequence folder
(``kitti.py``), an EuRoC ASL folder (``euroc.py``) or a rosbag2 folder (``rosbag.py``).
"""
