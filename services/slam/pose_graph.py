"""Keyframe pose graph over gtsam ``Pose3``: odometry chain, loop constraints, optimisation.

Vertices are keyframes (4x4 camera-to-world poses, KITTI camera convention). Factors:

* a tight prior on the first keyframe (it is the map origin, this fixes the gauge);
* one ``BetweenFactorPose3`` per consecutive keyframe pair, measured from the front-end poses or, when
  the back end runs the local bundle adjustment (services/slam/local_mapping.py), from its refined poses;
* one ``BetweenFactorPose3`` per accepted loop, wrapped in a robust kernel so that a wrong loop that
  slipped through verification bends the map much less than a Gaussian factor would.

Two solvers are offered (``PoseGraphConfig.method``); measured with ``bench/bench_pose_graph.py``
(5000 keyframes, 250 loops, shared 2-core box, medians; see bench/results/pose-graph-*.md):

* ``"isam2"`` (default): ISAM2 (Kaess et al., IJRR 2012) fed one keyframe at a time: 0.7 ms per odometry
  keyframe, 39 ms per loop (update + relinearisation + all 5000 poses as arrays, p95 157 ms).
* ``"lm"``: Levenberg-Marquardt over the whole graph on every ``optimise()``: 620 ms per solve.
  Both reach the same poses (largest difference 1 mm), so ISAM2 is the default: loops come every few
  keyframes along a revisit and LM would cost 16x more per loop.

Noise models (gtsam orders a Pose3 tangent vector as rotation (rad, 3) then translation (m, 3)):

* Odometry sigmas grow with the distance driven on the edge: stereo VO drifts ~1-2 % of distance
  in translation (VISO2-S ~1.9 %, ORB-SLAM2 ~0.5-0.7 % on KITTI) and ~0.0005 rad/m in heading.
  A floor keeps near-stationary edges from becoming infinitely stiff.
* Loop sigmas reflect a PnP pose from stereo points at 5-40 m depth: ~0.2 m, ~0.01 rad.
* The prior is 1e-6 (rad, m): the first keyframe is the origin by definition.
* Robust kernel: Huber (k = 1.345 whitened sigmas) by default. Measured on two drifting square laps
  with one injected wrong loop (``tests/test_slam_backend.py``; ATE in m, clean -> with the wrong loop):
  Gaussian 0.69 -> 44; Huber 0.69 -> 0.87-1.2; Cauchy 0.69 -> 0.69. But Cauchy is not convex: with a
  larger heading drift (0.06-0.11 deg per 2 m keyframe) it stalls on *true* loops (ATE 7.8 -> 2.3 and
  15.8 -> 14.2 where Huber reaches 0.9 and 1.9), because a true loop that starts 20+ sigmas away gets
  almost no weight. Loops are already verified geometrically and by temporal consistency, so the
  kernel is the second line of defence, and Huber's guaranteed convergence wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np


class PoseGraphError(ValueError):
    """Base class for bad input to :class:`PoseGraph`."""


class InvalidPoseError(PoseGraphError):
    """A pose is not a finite 4x4 rigid transform."""


class UnknownKeyframeError(PoseGraphError):
    """A keyframe id referenced by an edge is not in the graph."""


class DuplicateKeyframeError(PoseGraphError):
    """A keyframe id was added twice."""


ROBUST_KERNELS = ("huber", "cauchy", "none")
METHODS = ("isam2", "lm")


@dataclass(frozen=True)
class PoseGraphConfig:
    """Noise models and solver choice for :class:`PoseGraph` (see the module docstring for why)."""

    prior_sigma: float = 1e-6
    odom_sigma_rot_min: float = 0.001  # rad, floor for short edges
    odom_sigma_rot_per_m: float = 0.0005  # rad per metre driven
    odom_sigma_trans_min: float = 0.01  # m
    odom_sigma_trans_per_m: float = 0.02  # 2 % of the distance driven
    # a keyframe without prev_id (the front end lost track and restarted) is held by a loose prior
    # at its front-end pose until a loop connects it
    unconnected_sigma_rot: float = 1.0
    unconnected_sigma_trans: float = 100.0
    loop_sigma_rot: float = 0.01  # rad
    loop_sigma_trans: float = 0.2  # m
    robust_kernel: str = "huber"
    robust_k: float = 1.345  # in whitened units (sigmas)
    method: str = "isam2"
    isam2_relinearize_threshold: float = 0.01
    isam2_extra_updates: int = 4  # extra ISAM2 iterations after a loop, lets the robust weights settle
    lm_max_iterations: int = 100
    lm_relative_error_tol: float = 1e-6

    def __post_init__(self) -> None:
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"robust_kernel must be one of {ROBUST_KERNELS}, got {self.robust_kernel!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        sigmas = (self.prior_sigma, self.odom_sigma_rot_min, self.odom_sigma_trans_min,
                  self.loop_sigma_rot, self.loop_sigma_trans, self.robust_k,
                  self.unconnected_sigma_rot, self.unconnected_sigma_trans)
        if min(sigmas) <= 0:
            raise ValueError(f"sigmas and robust_k must be > 0, got {sigmas}")
        if self.odom_sigma_rot_per_m < 0 or self.odom_sigma_trans_per_m < 0:
            raise ValueError("per-metre odometry sigmas must be >= 0")


@dataclass(frozen=True)
class OdometryEdge:
    """Consecutive keyframes ``prev`` -> ``cur``; ``distance`` driven (m), ``T_prev_cur`` measured."""

    prev: int
    cur: int
    distance: float
    T_prev_cur: np.ndarray


@dataclass(frozen=True)
class LoopEdge:
    """Loop constraint: ``T_a_b`` is b's pose in a's frame; ``distance`` between camera centres (m)."""

    a: int
    b: int
    T_a_b: np.ndarray
    distance: float


def as_pose3(matrix: np.ndarray, what: str = "pose") -> gtsam.Pose3:
    """Convert a 4x4 rigid transform to ``gtsam.Pose3``; re-orthonormalise tiny rotation errors.

    Raises :class:`InvalidPoseError` when the matrix is not 4x4, not finite, has a bottom row other
    than (0, 0, 0, 1) or a rotation block farther than 1e-3 from a rotation.
    """
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4):
        raise InvalidPoseError(f"{what} must be 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InvalidPoseError(f"{what} has non-finite entries")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise InvalidPoseError(f"{what} bottom row must be (0, 0, 0, 1), got {m[3]}")
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or np.linalg.det(r) < 0:
        raise InvalidPoseError(f"{what} rotation block is not a rotation matrix")
    u, _, vt = np.linalg.svd(r)
    return gtsam.Pose3(gtsam.Rot3(u @ vt), m[:3, 3].copy())


def _diagonal(sigma_rot: float, sigma_trans: float) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [sigma_trans] * 3))


class PoseGraph:
    """Keyframe pose graph; see the module docstring for factors, noise models and solvers.

    Keyframes must be added in order (a keyframe's ``prev_id`` must already be in the graph).
    ``optimise()`` returns ``{id: 4x4 camera-to-world}`` for every keyframe.
    """

    def __init__(self, config: PoseGraphConfig | None = None) -> None:
        self.config = config or PoseGraphConfig()
        self._frontend: dict[int, gtsam.Pose3] = {}
        self._estimates: dict[int, gtsam.Pose3] = {}
        self._order: list[int] = []
        self.odometry_edges: list[OdometryEdge] = []
        self.loop_edges: list[LoopEdge] = []
        # LM keeps the whole graph; ISAM2 keeps it inside the solver
        self._graph = gtsam.NonlinearFactorGraph()
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
        self._isam: gtsam.ISAM2 | None = None
        if self.config.method == "isam2":
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(self.config.isam2_relinearize_threshold)
            params.relinearizeSkip = 1
            self._isam = gtsam.ISAM2(params)
        self._dirty = False

    # ---- building -------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, kf_id: int) -> bool:
        return kf_id in self._frontend

    @property
    def ids(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return list(self._order)

    def add_keyframe(self, kf_id: int, pose: np.ndarray, prev_id: int | None = None,
                     distance: float | None = None, odometry: np.ndarray | None = None) -> None:
        """Add keyframe ``kf_id`` with its front-end pose (4x4 camera-to-world).

        The first keyframe gets the origin prior. A later keyframe with ``prev_id`` gets an odometry
        factor ``inv(pose[prev]) @ pose`` with sigmas scaled by ``distance`` (m driven since
        ``prev_id``; the camera-centre distance when None); ``odometry`` (4x4, keyframe in ``prev_id``'s
        frame) replaces that measurement, e.g. by the local bundle adjustment's refined relative pose.
        A later keyframe with ``prev_id=None`` is
        held by a loose prior (front end restarted). Its initial estimate is the current estimate of
        ``prev_id`` composed with the odometry, so it follows earlier loop corrections.
        """
        kf_id = int(kf_id)
        if kf_id in self._frontend:
            raise DuplicateKeyframeError(f"keyframe {kf_id} is already in the pose graph")
        pose3 = as_pose3(pose, f"pose of keyframe {kf_id}")
        factors = gtsam.NonlinearFactorGraph()
        if not self._order:
            factors.add(gtsam.PriorFactorPose3(kf_id, pose3, _diagonal(self.config.prior_sigma,
                                                                       self.config.prior_sigma)))
            initial = pose3
        elif prev_id is None:
            noise = _diagonal(self.config.unconnected_sigma_rot, self.config.unconnected_sigma_trans)
            factors.add(gtsam.PriorFactorPose3(kf_id, pose3, noise))
            initial = pose3
        else:
            prev_id = int(prev_id)
            if prev_id not in self._frontend:
                raise UnknownKeyframeError(f"prev_id {prev_id} of keyframe {kf_id} is not in the graph")
            odom = self._frontend[prev_id].between(pose3) if odometry is None else \
                as_pose3(odometry, f"odometry of keyframe {kf_id}")
            dist = float(np.linalg.norm(odom.translation())) if distance is None else float(distance)
            if not np.isfinite(dist) or dist < 0:
                raise PoseGraphError(f"distance of keyframe {kf_id} must be finite and >= 0, got {distance}")
            factors.add(gtsam.BetweenFactorPose3(prev_id, kf_id, odom, self._odometry_noise(dist)))
            self.odometry_edges.append(OdometryEdge(prev_id, kf_id, dist, odom.matrix()))
            initial = self._estimates[prev_id].compose(odom)
        self._frontend[kf_id] = pose3
        self._estimates[kf_id] = initial
        self._order.append(kf_id)
        values = gtsam.Values()
        values.insert(kf_id, initial)
        self._push(factors, values)

    def add_loop(self, a: int, b: int, T_a_b: np.ndarray) -> None:
        """Add a loop constraint: ``T_a_b`` is keyframe b's pose expressed in keyframe a's frame.

        The factor uses the loop sigmas and the configured robust kernel. Nothing is optimised
        until :meth:`optimise` is called.
        """
        a, b = int(a), int(b)
        for k in (a, b):
            if k not in self._frontend:
                raise UnknownKeyframeError(f"loop {a}-{b}: keyframe {k} is not in the graph")
        if a == b:
            raise PoseGraphError(f"loop from keyframe {a} to itself")
        rel = as_pose3(T_a_b, f"T_a_b of loop {a}-{b}")
        factors = gtsam.NonlinearFactorGraph()
        factors.add(gtsam.BetweenFactorPose3(a, b, rel, self._loop_noise()))
        self.loop_edges.append(LoopEdge(a, b, rel.matrix(), float(np.linalg.norm(rel.translation()))))
        self._push(factors, gtsam.Values())
        self._dirty = True

    # ---- solving --------------------------------------------------------------------------------

    def optimise(self) -> dict[int, np.ndarray]:
        """Optimise (ISAM2 iterations or an LM batch) and return ``{id: 4x4 camera-to-world}``."""
        if not self._order:
            return {}
        if self._isam is not None:
            self._flush_isam()
            # after a loop, let ISAM2 relinearise and re-weight the robust factors a few more times
            extra = self.config.isam2_extra_updates if self._dirty else 0
            for _ in range(extra):
                self._isam.update()
            result = self._isam.calculateEstimate()
        else:
            initial = gtsam.Values()
            for k, p in self._estimates.items():
                initial.insert(k, p)
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(self.config.lm_max_iterations)
            params.setRelativeErrorTol(self.config.lm_relative_error_tol)
            result = gtsam.LevenbergMarquardtOptimizer(self._graph, initial, params).optimize()
        self._estimates = {k: result.atPose3(k) for k in self._order}
        self._dirty = False
        return self.poses()

    def poses(self) -> dict[int, np.ndarray]:
        """Current estimates without optimising: last optimised poses, new keyframes by odometry."""
        return {k: self._estimates[k].matrix() for k in self._order}

    def estimate(self, kf_id: int) -> np.ndarray:
        """Current 4x4 estimate of one keyframe (see :meth:`poses`)."""
        if kf_id not in self._estimates:
            raise UnknownKeyframeError(f"keyframe {kf_id} is not in the graph")
        return self._estimates[kf_id].matrix()

    def frontend_poses(self) -> dict[int, np.ndarray]:
        """The poses as the front end reported them (before any optimisation)."""
        return {k: self._frontend[k].matrix() for k in self._order}

    def error(self) -> float:
        """Total factor-graph error (0.5 * sum of squared whitened residuals, robust) at the estimate."""
        values = gtsam.Values()
        for k, p in self._estimates.items():
            values.insert(k, p)
        graph = self._isam.getFactorsUnsafe() if self._isam is not None else self._graph
        return float(graph.error(values))

    # ---- internals ------------------------------------------------------------------------------

    def _odometry_noise(self, distance: float) -> gtsam.noiseModel.Diagonal:
        c = self.config
        return _diagonal(c.odom_sigma_rot_min + c.odom_sigma_rot_per_m * distance,
                         c.odom_sigma_trans_min + c.odom_sigma_trans_per_m * distance)

    def _loop_noise(self) -> gtsam.noiseModel.Base:
        c = self.config
        gaussian = _diagonal(c.loop_sigma_rot, c.loop_sigma_trans)
        if c.robust_kernel == "none":
            return gaussian
        if c.robust_kernel == "huber":
            kernel = gtsam.noiseModel.mEstimator.Huber.Create(c.robust_k)
        else:
            kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(c.robust_k)
        return gtsam.noiseModel.Robust.Create(kernel, gaussian)

    def _push(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        if self._isam is None:
            self._graph.push_back(factors)
            return
        # odometry keyframes go to ISAM2 at once (cheap); loops wait for optimise() so a caller can
        # add several loops and pay for one re-solve
        self._pending_graph.push_back(factors)
        self._pending_values.insert(values)
        if not self._dirty and values.size() > 0:
            self._flush_isam()

    def _flush_isam(self) -> None:
        if self._pending_graph.size() == 0 and self._pending_values.size() == 0:
            return
        self._isam.update(self._pending_graph, self._pending_values)
        self._pending_graph = gtsam.NonlinearFactorGraph()
        self._pending_values = gtsam.Values()
