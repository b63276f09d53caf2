"""``python -m services.ros2cam``: the live ROS 2 camera source (also ``mopp ros2cam``)."""

from services.ros2cam.service import main

if __name__ == "__main__":
    raise SystemExit(main())
