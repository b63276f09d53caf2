"""Loop closing on synthetic worlds: revisits are found and verified; look-alikes and wrong geometry are not.

The synthetic world (also used by ``tests/test_slam_backend.py``): random 3-D landmarks along a route, each
with a fixed random 256-bit ORB-like descriptor and a brightness; a keyframe observes the landmarks in
front of the camera with pixel and stereo-depth noise, flips a few descriptor bits per observation, adds
clutter features, and renders a small thumbnail from the landmark brightness. The front-end poses drift:
every step's translation is 1 % too long and its heading is biased, like a stereo VO.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from services.slam.keyframes import Keyframe
from services.slam.loop_closing import (
    KeyframeFormatError,
    LoopConfig,
    LoopDetector,
    relative_pose_error,
    verify_loop_geometry,
)
from shared.camera import StereoCamera

CAMERA = StereoCamera(fx=718.856, fy=718.856, cx=607.19, cy=185.22, baseline=0.5371, width=1241, height=376)
WIDTH, HEIGHT, BASELINE = 1241, 376, 0.537
THUMB_W, THUMB_H = 40, 12
SPACING = 2.0  # m between keyframes


# ---- synthetic world ------------------------------------------------------------------------------

def yaw(angle: float) -> np.ndarray:
    """4x4 rotation about the camera y axis (down): turns z (forward) towards x (right)."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    return T


def drive(segments: list[tuple[float, float]], spacing: float = SPACING) -> np.ndarray:
    """Ground-truth camera-to-world poses every ``spacing`` m; segments are (length m, total turn rad)."""
    poses = [np.eye(4)]
    for length, turn in segments:
        n = max(1, int(round(length / spacing)))
        step = yaw(turn / n)
        step[2, 3] = length / n
        for _ in range(n):
            poses.append(poses[-1] @ step)
    return np.array(poses)


def square_lap(side: float = 60.0, turn_radius: float = 10.0) -> list[tuple[float, float]]:
    """One lap of a square with rounded corners (right turns), as drive() segments."""
    return [(side, 0.0), (np.pi / 2 * turn_radius, np.pi / 2)] * 4


@dataclass
class Landmarks:
    points: np.ndarray  # (L, 3) world
    descriptors: np.ndarray  # (L, 32) uint8
    brightness: np.ndarray  # (L,)


def landmarks_along(poses: np.ndarray, rng: np.random.Generator, per_metre: float = 6.0) -> Landmarks:
    """Landmarks 4-14 m left and right of the track, 1.2 m below to 5 m above the camera."""
    centres = poses[:, :3, 3]
    forward = poses[:, :3, 2]
    right = poses[:, :3, 0]
    n_per_pose = int(per_metre * SPACING)
    idx = np.repeat(np.arange(len(poses)), n_per_pose)
    side = rng.choice([-1.0, 1.0], len(idx))
    lateral = side * rng.uniform(4.0, 14.0, len(idx))
    along = rng.uniform(-SPACING / 2, SPACING / 2, len(idx))
    height = rng.uniform(-5.0, 1.2, len(idx))
    points = centres[idx] + right[idx] * lateral[:, None] + forward[idx] * along[:, None]
    points[:, 1] += height
    return Landmarks(points, random_descriptors(rng, len(idx)), rng.uniform(0.0, 1.0, len(idx)))


def random_descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.integers(0, 256, (n, 32), dtype=np.uint8)


def flip_bits(desc: np.ndarray, rng: np.random.Generator, p: float) -> np.ndarray:
    """Flip each of the 256 bits with probability p (ORB re-detection noise)."""
    mask = np.packbits(rng.random((len(desc), 256)) < p, axis=1)
    return desc ^ mask


def project(points_cam: np.ndarray) -> np.ndarray:
    z = points_cam[:, 2]
    u = CAMERA.fx * points_cam[:, 0] / z + CAMERA.cx
    v = CAMERA.fy * points_cam[:, 1] / z + CAMERA.cy
    return np.stack([u, v], axis=1)


def thumbnail(uv: np.ndarray, brightness: np.ndarray) -> np.ndarray:
    """A THUMB_H x THUMB_W grey image: landmark brightness splatted at its pixel, blurred, normalised."""
    img = np.zeros((THUMB_H, THUMB_W), np.float32)
    cols = np.clip((uv[:, 0] / WIDTH * THUMB_W).astype(int), 0, THUMB_W - 1)
    rows = np.clip((uv[:, 1] / HEIGHT * THUMB_H).astype(int), 0, THUMB_H - 1)
    np.add.at(img, (rows, cols), brightness.astype(np.float32))
    img = cv2.GaussianBlur(img, (5, 5), 1.0)
    return (img - img.mean()) / (img.std() + 1e-6)


def observe(world: Landmarks, T_wc: np.ndarray, rng: np.random.Generator, max_features: int = 400,
            clutter: float = 0.25, bit_p: float = 0.03, px_noise: float = 0.5,
            disparity_noise: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints, descriptors, points_cam, thumbnail) of what camera T_wc sees."""
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    cam = (world.points - t) @ R
    front = (cam[:, 2] > 1.0) & (cam[:, 2] < 45.0)
    uv = np.full((len(cam), 2), -1.0)
    uv[front] = project(cam[front])
    in_image = (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    visible = np.flatnonzero(front & in_image)
    thumb = thumbnail(uv[visible], world.brightness[visible])
    if len(visible) > max_features:
        visible = rng.choice(visible, max_features, replace=False)
    kps = uv[visible] + rng.normal(0.0, px_noise, (len(visible), 2))
    disparity = CAMERA.fx * BASELINE / cam[visible, 2] + rng.normal(0.0, disparity_noise, len(visible))
    depth = np.where(disparity > 0.5, CAMERA.fx * BASELINE / np.maximum(disparity, 1e-6), np.nan)
    pts = np.stack([(kps[:, 0] - CAMERA.cx) / CAMERA.fx * depth, (kps[:, 1] - CAMERA.cy) / CAMERA.fy * depth,
                    depth], axis=1)
    desc = flip_bits(world.descriptors[visible], rng, bit_p)
    n_clutter = int(clutter * len(visible))
    kps = np.vstack([kps, rng.uniform((0, 0), (WIDTH, HEIGHT), (n_clutter, 2))])
    desc = np.vstack([desc, random_descriptors(rng, n_clutter)])
    pts = np.vstack([pts, rng.uniform((-10, -3, 3), (10, 2, 40), (n_clutter, 3))])
    order = rng.permutation(len(kps))
    return kps[order].astype(np.float32), desc[order], pts[order].astype(np.float32), thumb


def drift_poses(gt: np.ndarray, rng: np.random.Generator, scale: float = 0.01, yaw_bias: float = 2e-4,
                yaw_noise: float = 2e-4) -> tuple[np.ndarray, np.ndarray]:
    """Front-end poses (and per-step distances): each step 1 % long, heading biased and noisy."""
    fe = [np.eye(4)]
    dist = [0.0]
    for k in range(1, len(gt)):
        rel = np.linalg.inv(gt[k - 1]) @ gt[k]
        rel[:3, 3] *= 1.0 + scale
        rel = rel @ yaw(yaw_bias + rng.normal(0.0, yaw_noise))
        fe.append(fe[-1] @ rel)
        dist.append(float(np.linalg.norm(rel[:3, 3])))
    return np.array(fe), np.array(dist)


@dataclass
class Drive:
    keyframes: list[Keyframe]
    gt: np.ndarray
    frontend: np.ndarray
    world_of: np.ndarray  # which landmark set each keyframe saw


def make_drive(gt: np.ndarray, worlds: list[Landmarks], world_of: np.ndarray, seed: int,
               yaw_bias: float = 2e-4) -> Drive:
    """Keyframes along ground truth ``gt``; keyframe k observes ``worlds[world_of[k]]``."""
    rng = np.random.default_rng(seed)
    fe, dist = drift_poses(gt, rng, yaw_bias=yaw_bias)
    kfs = []
    for k, T in enumerate(gt):
        kps, desc, pts, thumb = observe(worlds[world_of[k]], T, rng)
        kfs.append(Keyframe(id=k, frame_index=5 * k, timestamp=0.5 * k, pose=fe[k], keypoints=kps,
                            descriptors=desc, points_cam=pts, thumbnail=thumb, distance=float(dist[k]),
                            prev_id=k - 1 if k else None))
    return Drive(kfs, gt, fe, np.asarray(world_of))


def lap_prefix(length: float) -> list[tuple[float, float]]:
    """The first ``length`` metres of square_lap() (a cut arc keeps its share of the turn)."""
    out, left = [], length
    for seg_len, turn in square_lap():
        if left <= 0:
            break
        take = min(seg_len, left)
        out.append((take, turn * take / seg_len))
        left -= take
    return out


def revisit_drive(seed: int = 1, overlap_m: float = 70.0, new_landmarks_on_revisit: bool = False,
                  yaw_bias: float = 2e-4) -> Drive:
    """A square lap (~303 m), then the first ``overlap_m`` of it again: a revisit in the same direction.

    With ``new_landmarks_on_revisit`` the second pass sees a different world with the same layout: the
    same landmark positions and brightness (so thumbnails and proximity agree) but new descriptors.
    """
    lap = square_lap()
    lap_poses = drive(lap)
    gt = drive(lap + lap_prefix(overlap_m))
    rng = np.random.default_rng(seed + 1000)
    world = landmarks_along(lap_poses, rng)
    worlds = [world]
    world_of = np.zeros(len(gt), int)
    if new_landmarks_on_revisit:
        worlds.append(Landmarks(world.points, random_descriptors(rng, len(world.points)), world.brightness))
        world_of[len(lap_poses):] = 1
    return make_drive(gt, worlds, world_of, seed, yaw_bias)


def no_revisit_drive(seed: int = 2) -> Drive:
    """An L-shaped route of ~350 m that never comes back."""
    gt = drive([(200.0, 0.0), (15.7, np.pi / 2), (140.0, 0.0)])
    world = landmarks_along(gt, np.random.default_rng(seed + 1000))
    return make_drive(gt, [world], np.zeros(len(gt), int), seed)


def lap_length_keyframes() -> int:
    return len(drive(square_lap()))


# ---- geometric verification ------------------------------------------------------------------------

def _pair(rng: np.random.Generator, offset: np.ndarray) -> tuple[tuple, tuple, np.ndarray]:
    """Observations of one place from the origin and from ``offset`` (a 4x4), plus the true T_a_b."""
    gt = drive([(40.0, 0.0)])
    world = landmarks_along(gt, rng)
    a = observe(world, gt[5], rng)
    b = observe(world, gt[5] @ offset, rng)
    return a, b, offset


def test_verification_accepts_same_place_and_recovers_relative_pose():
    rng = np.random.default_rng(10)
    offset = yaw(np.radians(4.0))
    offset[:3, 3] = (0.8, 0.05, 1.5)
    a, b, T_true = _pair(rng, offset)
    config = LoopConfig()
    K = np.array([[CAMERA.fx, 0, CAMERA.cx], [0, CAMERA.fy, CAMERA.cy], [0, 0, 1]])
    v = verify_loop_geometry(b[0], b[1], a[2], a[1], K, config)
    assert v.verified, v.reason
    assert v.inliers >= config.min_inliers
    dt, dr = relative_pose_error(T_true, v.T_a_b)
    assert dt < 0.15 and dr < 0.5, (dt, dr)


@pytest.mark.parametrize("corruption", ["shuffled_points", "random_depth"])
def test_verification_rejects_matching_descriptors_with_inconsistent_geometry(corruption):
    rng = np.random.default_rng(11)
    offset = np.eye(4)
    offset[2, 3] = 1.0
    a, b, _ = _pair(rng, offset)
    pts = a[2].copy()
    if corruption == "shuffled_points":
        pts = pts[rng.permutation(len(pts))]  # same descriptors, 3-D points belong to other features
    else:
        pts = pts * rng.uniform(0.3, 3.0, (len(pts), 1))  # right bearings, wrong depths
    config = LoopConfig()
    K = np.array([[CAMERA.fx, 0, CAMERA.cx], [0, CAMERA.fy, CAMERA.cy], [0, 0, 1]])
    intact = verify_loop_geometry(b[0], b[1], a[2], a[1], K, config)
    broken = verify_loop_geometry(b[0], b[1], pts, a[1], K, config)
    assert intact.verified  # the same pair with its true geometry passes
    assert broken.matches >= config.min_matches  # descriptors still match ...
    assert not broken.verified and broken.T_a_b is None  # ... but geometry does not
    assert broken.inliers < config.min_inliers


def test_verification_rejects_a_different_place():
    rng = np.random.default_rng(12)
    gt = drive([(40.0, 0.0)])
    a = observe(landmarks_along(gt, rng), gt[5], rng)
    b = observe(landmarks_along(gt, rng), gt[5], rng)  # same layout statistics, other landmarks
    K = np.array([[CAMERA.fx, 0, CAMERA.cx], [0, CAMERA.fy, CAMERA.cy], [0, 0, 1]])
    v = verify_loop_geometry(b[0], b[1], a[2], a[1], K, LoopConfig())
    assert not v.verified
    assert v.matches < LoopConfig().min_matches


# ---- the detector on whole drives -------------------------------------------------------------------

def run_detector(drive_: Drive, config: LoopConfig | None = None) -> tuple[LoopDetector, list]:
    detector = LoopDetector(CAMERA, config)
    loops = [loop for kf in drive_.keyframes if (loop := detector.process(kf)) is not None]
    return detector, loops


def test_detector_finds_the_revisit_and_only_true_loops():
    d = revisit_drive()
    detector, loops = run_detector(d)
    lap = lap_length_keyframes()
    # the overlap is 35 keyframes; a loop needs 3 consecutive verifications, then starts afresh
    assert len(loops) >= 6, detector.stats
    for loop in loops:
        # a true loop: both keyframes really are close (the last corner already sees the start)
        assert loop.b - loop.a > 100.0 / SPACING, (loop.a, loop.b)
        assert np.linalg.norm(d.gt[loop.a][:3, 3] - d.gt[loop.b][:3, 3]) < 10.0
        T_true = np.linalg.inv(d.gt[loop.a]) @ d.gt[loop.b]
        dt, dr = relative_pose_error(T_true, loop.T_a_b)
        assert dt < 0.3 and dr < 1.0, (loop.a, loop.b, dt, dr)
        assert loop.inliers >= LoopConfig().min_inliers
        assert loop.distance == pytest.approx(np.linalg.norm(T_true[:3, 3]), abs=0.3)
    assert sum(loop.b >= lap for loop in loops) >= 6  # most come from the driven-again side
    # the drift really was there: the front end misplaces the revisit by metres
    drift = np.linalg.norm(d.frontend[lap][:3, 3] - d.frontend[0][:3, 3])
    assert drift > 2.0


def test_no_loop_on_repeated_layout_with_different_landmarks():
    d = revisit_drive(new_landmarks_on_revisit=True)
    lap = lap_length_keyframes()
    detector = LoopDetector(CAMERA)
    proposed = 0
    for kf in d.keyframes:
        loop = detector.process(kf)
        if kf.id >= lap:
            proposed += len(detector.last_report.candidates)
            assert not any(v.verified for v in detector.last_report.verifications.values())
            assert loop is None
        elif loop is not None:  # the last corner of lap 1 sees the start: same world, a true loop
            assert d.world_of[loop.a] == d.world_of[loop.b]
    assert proposed >= 30  # proximity and thumbnails did propose the look-alikes


def test_no_loop_on_a_route_without_revisits_even_with_proximity_disabled():
    d = no_revisit_drive()
    # a huge radius makes every keyframe older than 100 m a candidate: only verification stands guard
    detector, loops = run_detector(d, LoopConfig(radius_m=1e4, max_view_angle_deg=180.0))
    assert detector.stats["candidates"] >= 100
    assert loops == []


def test_one_isolated_verification_is_not_accepted():
    """Only keyframe lap+5 of the second pass sees the old world: it verifies, but alone it is no loop."""
    lap_poses = drive(square_lap())
    lap = len(lap_poses)
    gt = drive(square_lap() + lap_prefix(40.0))
    rng = np.random.default_rng(1001)
    world = landmarks_along(lap_poses, rng)
    look_alike = Landmarks(world.points, random_descriptors(rng, len(world.points)), world.brightness)
    world_of = np.zeros(len(gt), int)
    world_of[lap:] = 1
    world_of[lap + 5] = 0
    d = make_drive(gt, [world, look_alike], world_of, seed=5)
    strict, loops_3 = run_detector(d, LoopConfig(required_consecutive=3))
    _, loops_1 = run_detector(d, LoopConfig(required_consecutive=1))
    assert [loop.b for loop in loops_1 if loop.b >= lap] == [lap + 5]  # it does verify ...
    assert [loop.b for loop in loops_3 if loop.b >= lap] == []  # ... but needs two more in a row


def test_bad_keyframes_are_rejected_with_clear_errors():
    d = no_revisit_drive()
    kf = d.keyframes[0]
    detector = LoopDetector(CAMERA)
    bad_desc = Keyframe(**{**kf.__dict__, "descriptors": kf.descriptors.astype(np.int32)})
    with pytest.raises(KeyframeFormatError, match="descriptors must be uint8"):
        detector.process(bad_desc)
    bad_pts = Keyframe(**{**kf.__dict__, "points_cam": kf.points_cam[:-1]})
    with pytest.raises(KeyframeFormatError, match="points_cam"):
        detector.process(bad_pts)
    detector.process(kf)
    with pytest.raises(KeyframeFormatError, match="already processed"):
        detector.process(kf)
    other = Keyframe(**{**d.keyframes[1].__dict__, "thumbnail": np.zeros((3, 3))})
    with pytest.raises(KeyframeFormatError, match="thumbnail"):
        detector.process(other)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        LoopDetector(StereoCamera(float("nan"), 1.0, 0.0, 0.0, 0.5, 4, 4))


# ---- real KITTI frames (../shared/data/kitti-mini, sequence 06 frames 0-50, no loop in the clip) --------

@pytest.fixture(scope="module")
def kitti_features():
    from services.slam.stereo import OrbExtractor, extract_stereo_features
    from shared.kitti import KittiSequence
    from tests.conftest import require_shared

    root = require_shared("data", "kitti-mini")
    seq = KittiSequence.open(root, "06")
    camera = seq.calibration
    extractor = OrbExtractor()
    frames = (0, 10, 12, 50)
    features = {i: extract_stereo_features(*seq.read(i), camera, extractor) for i in frames}
    return camera, seq.ground_truth, features


def test_real_frames_same_place_verifies_with_the_true_relative_pose(kitti_features):
    camera, gt, feats = kitti_features
    a, b = feats[10], feats[12]  # 2.4 m apart on the same street
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    v = verify_loop_geometry(b.keypoints, b.descriptors, a.points_cam, a.descriptors, K, LoopConfig())
    assert v.verified, v.reason
    dt, dr = relative_pose_error(np.linalg.inv(gt[10]) @ gt[12], v.T_a_b)
    assert dt < 0.15 and dr < 1.0, (dt, dr)


@pytest.mark.parametrize(("older", "newer"), [(0, 50), (10, 50)])
def test_real_frames_of_different_places_are_rejected(kitti_features, older, newer):
    camera, _, feats = kitti_features
    a, b = feats[older], feats[newer]  # 48-60 m apart: different street sections
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    v = verify_loop_geometry(b.keypoints, b.descriptors, a.points_cam, a.descriptors, K, LoopConfig())
    assert not v.verified
    assert v.T_a_b is None
