"""Every Zenoh key expression MOPP uses, defined once.

Services import these names; no other module spells a key as a string. Keys are grouped by the
service that publishes (or answers) them; the diagram in README.md shows who listens.

Every key lives under a **namespace** (one vehicle, or one fleet; ``mopp`` by default), so that two
stacks can share one Zenoh network without colliding. :class:`KeySpace` builds every key of one
namespace; the module-level names below are the default namespace's, for code that runs one stack.

>>> KeySpace("car1").camera_stereo
'car1/camera/stereo'
>>> KeySpace().plan
'mopp/plan'
>>> KeySpace("fleet/car1").detector_edge(3, 4)
'fleet/car1/detector/edge/3/4'
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "mopp"

# A namespace is one or more '/'-separated chunks of letters, digits, '_' and '-', starting with a letter:
# no wildcard ('*', '$*'), no '?' or '#', no empty chunk, so it is always a valid, literal key prefix.
_CHUNK = r"[A-Za-z][A-Za-z0-9_-]{0,62}"
_NAMESPACE = re.compile(rf"{_CHUNK}(/{_CHUNK}){{0,3}}")


def check_namespace(namespace: str) -> str:
    """Return ``namespace`` if it is a valid key prefix, else raise ValueError with one clear line.

    >>> check_namespace("car-2")
    'car-2'
    >>> check_namespace("a*b")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: namespace 'a*b' is not a valid key prefix: ...
    """
    if not isinstance(namespace, str) or not _NAMESPACE.fullmatch(namespace):
        raise ValueError(f"namespace {namespace!r} is not a valid key prefix: use letters, digits, '_' and '-' "
                         "(starting with a letter), chunks joined by '/'")
    return namespace


ENV_NAMESPACE = "MOPP_NAMESPACE"  # the namespace of a service or tool not given --namespace


def namespace_argument(text: str) -> str:
    """``--namespace`` of a service or tool: a valid key prefix, or argparse's one-line usage error."""
    import argparse  # only the command lines need it

    try:
        return check_namespace(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


@dataclass(frozen=True)
class KeySpace:
    """All key expressions of one namespace (a vehicle or a fleet)."""

    namespace: str = PREFIX

    def __post_init__(self) -> None:
        check_namespace(self.namespace)

    def _key(self, suffix: str) -> str:
        return f"{self.namespace}/{suffix}"

    # camera source -> slam, detector
    @property
    def camera_stereo(self) -> str:
        return self._key("camera/stereo")

    @property
    def camera_calibration(self) -> str:
        """Published once and answered as a queryable."""
        return self._key("camera/calibration")

    @property
    def camera_end(self) -> str:
        """End of sequence; also answered by the source until SLAM has finished."""
        return self._key("camera/end")

    @property
    def camera_gnss(self) -> str:
        """GNSS fixes of the source (KITTI OXTS, NavSatFix), when it has them."""
        return self._key("camera/gnss")

    @property
    def camera_imu(self) -> str:
        """IMU samples of the source, in batches, when it has them."""
        return self._key("camera/imu")

    # slam -> planner, detector
    @property
    def slam_keyframe(self) -> str:
        return self._key("slam/keyframe")

    @property
    def slam_loop(self) -> str:
        return self._key("slam/loop")

    @property
    def slam_poses(self) -> str:
        return self._key("slam/poses")

    @property
    def slam_graph(self) -> str:
        """Queryable: the whole keyframe graph, for late joiners."""
        return self._key("slam/graph")

    @property
    def slam_status(self) -> str:
        """Tracking state changes (lost, recovered)."""
        return self._key("slam/status")

    # slam -> fleet (docs/fleet.md): place descriptors cross vehicles, images never do
    @property
    def slam_descriptor(self) -> str:
        """One compact place descriptor per keyframe (shared/messages.py ``PlaceDescriptor``)."""
        return self._key("slam/descriptor")

    @property
    def slam_places(self) -> str:
        """Queryable: the place descriptors so far (``PlacesSnapshot``, ``?after=<id>`` pages), for a late fleet."""
        return self._key("slam/places")

    @property
    def slam_verify(self) -> str:
        """Queryable: verify a candidate match against one of this vehicle's keyframes (``VerifyRequest``)."""
        return self._key("slam/verify")

    # detector -> planner
    @property
    def detector_edge_pattern(self) -> str:
        return self._key("detector/edge/*/*")

    @property
    def detector_counts(self) -> str:
        """Queryable: every edge count so far, for late joiners."""
        return self._key("detector/counts")

    def detector_edge(self, a: int, b: int) -> str:
        """Key of the vehicle counts along the odometry edge from keyframe ``a`` to keyframe ``b``."""
        return self._key(f"detector/edge/{int(a)}/{int(b)}")

    # fleet (queryable, in the fleet's namespace)
    @property
    def fleet_summary(self) -> str:
        """The fleet service's vehicles, their labels and fragments (JSON)."""
        return self._key("fleet/summary")

    # planner (queryables)
    @property
    def plan(self) -> str:
        return self._key("plan")

    @property
    def graph(self) -> str:
        return self._key("graph")

    @property
    def planner_plans(self) -> str:
        """Every plan the planner answered, whoever asked (shared/plan.py ``PlanAnnouncement``): the bridges
        forward them, so a plan asked with ``mopp plan`` or ``z_get`` reaches ROS 2 and Foxglove too."""
        return self._key("planner/plans")

    # every service
    @property
    def alive_pattern(self) -> str:
        return self._key("alive/*")

    @property
    def stats_pattern(self) -> str:
        return self._key("stats/*")

    def alive(self, service: str) -> str:
        """Liveliness token key of one service (router, slam, detector, planner, replay)."""
        return self._key(f"alive/{service}")

    def stats(self, service: str) -> str:
        """Queryable key where a service reports its counters (messages received, rejected, dropped)."""
        return self._key(f"stats/{service}")


DEFAULT = KeySpace(PREFIX)

# What never leaves a vehicle's router for the mesh (shared/mesh_policy.py): the camera's frames, and with them
# everything else its source publishes (calibration, GNSS, IMU); SLAM and the detector run next to the camera.
# ``**`` spans any namespace depth (``mopp/car1``, ``fleet/car1``).
VEHICLE_ONLY_PATTERNS = ("**/camera/**",)

# The default namespace's keys, for code that runs one stack.
CAMERA_STEREO = DEFAULT.camera_stereo
CAMERA_CALIBRATION = DEFAULT.camera_calibration
CAMERA_END = DEFAULT.camera_end
CAMERA_GNSS = DEFAULT.camera_gnss
CAMERA_IMU = DEFAULT.camera_imu

SLAM_KEYFRAME = DEFAULT.slam_keyframe
SLAM_LOOP = DEFAULT.slam_loop
SLAM_POSES = DEFAULT.slam_poses
SLAM_GRAPH = DEFAULT.slam_graph
SLAM_STATUS = DEFAULT.slam_status

DETECTOR_EDGE_PATTERN = DEFAULT.detector_edge_pattern
DETECTOR_COUNTS = DEFAULT.detector_counts

PLAN = DEFAULT.plan
GRAPH = DEFAULT.graph
PLANNER_PLANS = DEFAULT.planner_plans

ALIVE_PATTERN = DEFAULT.alive_pattern
STATS_PATTERN = DEFAULT.stats_pattern


def detector_edge(a: int, b: int) -> str:
    """Key of the vehicle counts along the odometry edge from keyframe ``a`` to keyframe ``b``."""
    return DEFAULT.detector_edge(a, b)


def alive(service: str) -> str:
    """Liveliness token key of one service (router, slam, detector, planner, replay)."""
    return DEFAULT.alive(service)


def stats(service: str) -> str:
    """Queryable key where a service reports its counters (messages received, rejected, dropped)."""
    return DEFAULT.stats(service)


FLEET = "fleet"  # the reserved chunk of the merged map's namespace: ``mopp/fleet``; no vehicle may take it


def vehicle_namespace(vehicle: str, root: str = PREFIX) -> str:
    """The namespace of vehicle ``vehicle``'s stack (docs/fleet.md): ``mopp/<vehicle>``.

    >>> vehicle_namespace("car1")
    'mopp/car1'
    >>> vehicle_namespace("fleet")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: vehicle name 'fleet' is reserved ...
    """
    if vehicle == FLEET:
        raise ValueError(f"vehicle name {FLEET!r} is reserved for the merged map's namespace ({root}/{FLEET})")
    if not isinstance(vehicle, str) or not re.fullmatch(_CHUNK, vehicle):
        raise ValueError(f"vehicle name {vehicle!r} is not a valid key chunk: use letters, digits, '_' and '-', "
                         "starting with a letter, no '/'")
    return check_namespace(f"{root}/{vehicle}")


def fleet_namespace(root: str = PREFIX) -> str:
    """The namespace the fleet service publishes the merged map in (``mopp/fleet``)."""
    return check_namespace(f"{root}/{FLEET}")


def vehicle_of_key(key: str, root: str = PREFIX) -> str | None:
    """The vehicle whose namespace ``key`` lies in (``mopp/car1/slam/keyframe`` -> ``car1``), else None.

    >>> vehicle_of_key("mopp/car1/slam/keyframe"), vehicle_of_key("mopp/fleet/slam/keyframe")
    ('car1', None)
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != root or parts[1] == FLEET or not re.fullmatch(_CHUNK, parts[1]):
        return None
    return parts[1]


def service_of_alive_key(key: str) -> str:
    """Service name from a liveliness key ``<namespace>/alive/<service>``."""
    return str(key).rsplit("/", 1)[-1]


def edge_of_detector_key(key: str) -> tuple[int, int] | None:
    """The keyframe ids ``(a, b)`` a ``<namespace>/detector/edge/<a>/<b>`` key names, or None for another key.

    >>> edge_of_detector_key("fleet/car1/detector/edge/3/4")
    (3, 4)
    >>> edge_of_detector_key("mopp/detector/edge/3/x") is None
    True
    """
    parts = str(key).split("/")
    if len(parts) < 4 or parts[-4:-2] != ["detector", "edge"] or not all(p.isascii() and p.isdigit()
                                                                       for p in parts[-2:]):
        return None
    return int(parts[-2]), int(parts[-1])
