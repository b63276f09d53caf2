"""Every Zenoh key expression MOPP uses, defined once.

Services import these names; no other module spells a key as a string. Keys are grouped by the
service that publishes (or answers) them; the diagram in README.md shows who listens.
"""

from __future__ import annotations

PREFIX = "mopp"

# replay -> slam, detector
CAMERA_STEREO = f"{PREFIX}/camera/stereo"
CAMERA_CALIBRATION = f"{PREFIX}/camera/calibration"  # published once and answered as a queryable
CAMERA_END = f"{PREFIX}/camera/end"  # end of sequence; also answered by the replay until SLAM has finished

# slam -> planner, detector
SLAM_KEYFRAME = f"{PREFIX}/slam/keyframe"
SLAM_LOOP = f"{PREFIX}/slam/loop"
SLAM_POSES = f"{PREFIX}/slam/poses"
SLAM_GRAPH = f"{PREFIX}/slam/graph"  # queryable: the whole keyframe graph, for late joiners
SLAM_STATUS = f"{PREFIX}/slam/status"  # tracking state changes (lost, recovered)

# detector -> planner
DETECTOR_EDGE_PATTERN = f"{PREFIX}/detector/edge/*/*"
DETECTOR_COUNTS = f"{PREFIX}/detector/counts"  # queryable: every edge count so far, for late joiners

# planner (queryables)
PLAN = f"{PREFIX}/plan"
GRAPH = f"{PREFIX}/graph"

# every service
ALIVE_PATTERN = f"{PREFIX}/alive/*"
STATS_PATTERN = f"{PREFIX}/stats/*"


def detector_edge(a: int, b: int) -> str:
    """Key of the vehicle counts along the odometry edge from keyframe ``a`` to keyframe ``b``."""
    return f"{PREFIX}/detector/edge/{int(a)}/{int(b)}"


def alive(service: str) -> str:
    """Liveliness token key of one service (router, slam, detector, planner, replay)."""
    return f"{PREFIX}/alive/{service}"


def stats(service: str) -> str:
    """Queryable key where a service reports its counters (messages received, rejected, dropped)."""
    return f"{PREFIX}/stats/{service}"


def service_of_alive_key(key: str) -> str:
    """Service name from a liveliness key ``mopp/alive/<service>``."""
    return str(key).rsplit("/", 1)[-1]
