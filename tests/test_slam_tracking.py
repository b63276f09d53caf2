"""SLAM front end on a synthetic stereo scene rendered here, plus its pure parts (camera, stereo, metrics).

The scene is a textured "street": a ground plane, two building walls and a far wall, ray-cast for the left
and right cameras of a rectified pair at known poses. Tracking must recover the motion; black, corrupt,
wrongly shaped and missing frames must be reported, not crash.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.slam.affine_klt import track_affine_cells
from services.slam.evaluation import (
    absolute_trajectory_error,
    endpoint_drift_percent,
    path_length,
    relative_pose_errors,
    segment_errors,
    umeyama_alignment,
)
from services.slam.keyframes import KeyframePolicy, KeyframeStats, make_thumbnail
from services.slam.pose_refine import PoseRefineConfig, refine_pose
from services.slam.stereo import (
    FeatureConfig,
    OrbExtractor,
    StereoFeatures,
    bucket_by_grid,
    extract_stereo_features,
)
from services.slam.system import SlamSystem
from services.slam.tracking import (
    Tracker,
    TrackingState,
    check_frame,
    track_scale_binned,
)
from shared.camera import StereoCamera

CAMERA = StereoCamera(fx=320.0, fy=320.0, cx=256.0, cy=88.0, baseline=0.54, width=512, height=176)

# Planes in world coordinates (x right, y down, z forward): normal n, offset c (n . X = c), tangent axes.
PLANES = [
    (np.array([0.0, 1.0, 0.0]), 1.6, np.array([1.0, 0, 0]), np.array([0, 0, 1.0])),  # ground, 1.6 m below
    (np.array([1.0, 0.0, 0.0]), -6.0, np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),  # left wall
    (np.array([1.0, 0.0, 0.0]), 6.0, np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),  # right wall
    (np.array([0.0, 0.0, 1.0]), 90.0, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])),  # far wall
]
TEXELS_PER_METRE = 40.0


def make_texture(size: int = 1024, seed: int = 3) -> np.ndarray:
    """Multi-scale blurred noise: corners at every scale, smooth enough for KLT."""
    rng = np.random.default_rng(seed)
    texture = np.zeros((size, size), np.float32)
    for cells, weight in ((8, 0.6), (32, 1.0), (128, 0.8)):
        noise = rng.random((cells, cells)).astype(np.float32)
        texture += weight * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    texture = cv2.GaussianBlur(texture, (0, 0), 2.0)
    texture -= texture.min()
    return (255 * texture / texture.max()).astype(np.float32)


TEXTURE = make_texture()


def render(pose: np.ndarray, right: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene from camera-to-world ``pose`` (left camera; right: shifted by the baseline).

    Returns (grey uint8 image, depth z per pixel in the left camera's sense).
    """
    rotation, centre = pose[:3, :3], pose[:3, 3].copy()
    if right:
        centre = centre + rotation @ np.array([CAMERA.baseline, 0.0, 0.0])
    u, v = np.meshgrid(np.arange(CAMERA.width, dtype=np.float64), np.arange(CAMERA.height, dtype=np.float64))
    rays_cam = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u)], axis=-1)
    rays = rays_cam @ rotation.T
    best = np.full(u.shape, np.inf)
    tex_u, tex_v = np.zeros_like(u), np.zeros_like(u)
    for k, (normal, offset, axis1, axis2) in enumerate(PLANES):
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a plane never hit it
            t = (offset - normal @ centre) / (rays @ normal)
            t = np.where(np.isfinite(t), t, -1.0)
        hit = (t > 0) & (t < best)
        points = centre + rays * t[..., None]
        best = np.where(hit, t, best)
        # each plane gets its own region of the (wrapping) texture
        tex_u = np.where(hit, points @ axis1 * TEXELS_PER_METRE + 211.0 * k, tex_u)
        tex_v = np.where(hit, points @ axis2 * TEXELS_PER_METRE + 307.0 * k, tex_v)
    size = TEXTURE.shape[0]
    image = cv2.remap(
        TEXTURE,
        np.mod(tex_u, size).astype(np.float32),
        np.mod(tex_v, size).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return np.clip(image, 0, 255).astype(np.uint8), best


def pose_at(i: int) -> np.ndarray:
    """Ground-truth trajectory: forward 1.0 m/frame, gentle yaw and sway (like a car at 36 km/h, 10 Hz)."""
    yaw = np.radians(0.4 * i)
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
    pose[:3, 3] = [0.3 * np.sin(0.2 * i), 0.02 * np.sin(0.5 * i), 1.0 * i]
    return pose


def stereo_pair(i: int) -> tuple[np.ndarray, np.ndarray]:
    return render(pose_at(i))[0], render(pose_at(i), right=True)[0]


@pytest.fixture(scope="module")
def frames() -> list[tuple[np.ndarray, np.ndarray]]:
    return [stereo_pair(i) for i in range(24)]


def run_system(frames: list, replace: dict[int, tuple[object, object]] | None = None) -> list:
    system = SlamSystem(CAMERA)
    results = []
    for i, (left, right) in enumerate(frames):
        if replace and i in replace:
            left, right = replace[i]
        results.append(system.process(i, 0.1 * i, left, right))
    return results


def pose_errors(results: list) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame position error (m) and rotation error (deg) against ground truth."""
    trans, rot = [], []
    for r in results:
        error = np.linalg.inv(pose_at(r.index)) @ r.pose
        trans.append(np.linalg.norm(error[:3, 3]))
        rot.append(np.degrees(np.linalg.norm(cv2.Rodrigues(error[:3, :3])[0])))
    return np.array(trans), np.array(rot)


# ------------------------------------------------------------------------------------------------ tracking
def test_motion_is_recovered_accurately(frames: list) -> None:
    results = run_system(frames)
    assert all(r.state is TrackingState.OK for r in results), [r.warnings for r in results]
    trans, rot = pose_errors(results)
    length = path_length(np.array([pose_at(i) for i in range(len(frames))]))
    assert trans[-1] < 0.01 * length, f"end error {trans[-1]:.3f} m over {length:.1f} m"
    # KLT on the smooth synthetic texture errs ~0.3-0.9 px (ground perspective), hence ~0.5 % and < 1 deg
    assert trans.max() < 0.25 and rot.max() < 0.8, (trans.max(), rot.max())
    keyframes = [r.keyframe for r in results if r.keyframe is not None]
    assert results[0].keyframe is not None and results[0].keyframe.extra["reason"] == "initial"
    assert 3 <= len(keyframes) < len(frames)
    assert all(kf.prev_id == kf.id - 1 for kf in keyframes[1:])
    # keyframe distance = travelled distance since the previous keyframe (1 m per frame here, plus sway)
    for a, b in zip(keyframes, keyframes[1:]):
        assert b.distance == pytest.approx(b.frame_index - a.frame_index, rel=0.05)


def test_keyframe_carries_consistent_stereo_data(frames: list) -> None:
    keyframe = run_system(frames[:2])[0].keyframe
    n = len(keyframe.keypoints)
    assert n >= 200
    assert keyframe.keypoints.shape == (n, 2) and keyframe.keypoints.dtype == np.float32
    assert keyframe.descriptors.shape == (n, 32) and keyframe.descriptors.dtype == np.uint8
    assert keyframe.points_cam.shape == (n, 3)
    uv, _ = CAMERA.project(keyframe.points_cam)
    np.testing.assert_allclose(uv, keyframe.keypoints, atol=1e-3)  # the 3-D point lies on the pixel's ray
    _, depth = render(pose_at(0))
    px = np.round(keyframe.keypoints).astype(int)
    true_depth = depth[px[:, 1], px[:, 0]]
    relative = np.abs(keyframe.points_cam[:, 2] - true_depth) / true_depth
    assert np.median(relative) < 0.01
    assert keyframe.thumbnail.shape == (20, 64) and abs(float(keyframe.thumbnail.std()) - 1.0) < 1e-3


@pytest.mark.parametrize(
    "bad",
    [
        "black",
        "noise",
        "wrong_shape",
        "none",
        "float",
        "colour",
    ],
)
def test_bad_frame_is_reported_and_tracking_continues(frames: list, bad: str) -> None:
    rng = np.random.default_rng(5)
    left, right = frames[10]
    broken = {
        "black": (np.zeros_like(left), np.zeros_like(right)),
        "noise": (
            rng.integers(0, 256, left.shape, dtype=np.uint8),
            rng.integers(0, 256, left.shape, np.uint8),
        ),
        "wrong_shape": (left[:50], right[:50]),
        "none": (None, None),
        "float": (left.astype(np.float32), right.astype(np.float32)),
        "colour": (cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR)),
    }[bad]
    results = run_system(frames[:16], replace={10: broken})
    assert results[10].state is TrackingState.LOST
    assert results[10].warnings and any("lost" in w for w in results[10].warnings)
    # the lost frame gets the constant-velocity prediction: still close to the truth
    trans, _ = pose_errors(results)
    assert trans[10] < 0.3
    recovered = first_recovery(results, after=10)
    assert recovered <= 12
    assert all(r.state is TrackingState.OK for r in results[recovered + 1 :])
    assert trans[-1] < 0.3


def first_recovery(results: list, after: int) -> int:
    """Index of the first RECOVERED frame after ``after``; every frame in between must be LOST."""
    for r in results[after + 1 :]:
        if r.state is TrackingState.RECOVERED:
            return r.index
        assert r.state is TrackingState.LOST, (r.index, r.state)
    raise AssertionError("never recovered")


def test_two_bad_frames_in_a_row_and_a_frozen_camera(frames: list) -> None:
    black = (np.zeros_like(frames[0][0]), np.zeros_like(frames[0][1]))
    results = run_system(frames[:16], replace={8: black, 9: black, 13: frames[12]})
    assert [results[i].state for i in (8, 9)] == [TrackingState.LOST, TrackingState.LOST]
    recovered = first_recovery(results, after=9)
    assert recovered <= 11
    if recovered == 11:  # frame 10 was too far from the last good frame for KLT: restarted from it
        assert any("re-initialised" in w for w in results[10].warnings)
        assert results[10].keyframe is not None and results[10].keyframe.extra["reinitialised"]
    # frame 13 repeats frame 12 (a frozen camera): its pose must be frame 12's, not a prediction
    np.testing.assert_allclose(results[13].pose[:3, 3], results[12].pose[:3, 3], atol=0.05)
    trans, _ = pose_errors(results)
    assert trans[-1] < 0.5


def test_relocalisation_by_descriptors_when_klt_has_nothing_to_follow(frames: list) -> None:
    """KLT source image unusable (here: black) -> ORB matching against the reference keyframe recovers."""
    tracker = Tracker(CAMERA)
    features = tracker.stereo_features(*frames[4])
    tracker.set_reference(pose_at(4), features, np.zeros_like(frames[4][0]))
    outcome = tracker.track(*frames[5])
    assert outcome.state is TrackingState.OK
    assert any("relocalised by ORB matching" in w for w in outcome.warnings), outcome.warnings
    error = np.linalg.inv(pose_at(5)) @ outcome.pose
    assert np.linalg.norm(error[:3, 3]) < 0.1
    follow_up = tracker.track(*frames[6])  # and KLT takes over again from the relocalised frame
    assert follow_up.state is TrackingState.OK and not follow_up.warnings


def test_missing_right_images_keep_tracking_but_delay_keyframes(frames: list) -> None:
    """Left-only frames are tracked against the reference's 3-D points; keyframes wait for a stereo pair."""
    replace = {i: (frames[i][0], None) for i in range(4, 9)}
    results = run_system(frames[:12], replace=replace)
    assert all(r.state is TrackingState.OK for r in results)
    assert all(results[i].keyframe is None for i in range(4, 9))
    assert any("right frame is NoneType" in w for i in range(4, 9) for w in results[i].warnings)
    assert results[9].keyframe is not None  # the first good pair renews the (by now weak) reference
    trans, _ = pose_errors(results)
    assert trans.max() < 0.3


def test_unusable_first_frames_do_not_crash(frames: list) -> None:
    system = SlamSystem(CAMERA)
    first = system.process(0, 0.0, np.zeros((CAMERA.height, CAMERA.width), np.uint8), None)
    assert first.state is TrackingState.LOST and first.keyframe is None and first.warnings
    second = system.process(1, 0.1, *frames[1])
    assert second.keyframe is not None and second.keyframe.id == 0  # starts from the first usable frame


def test_check_frame_messages() -> None:
    shape = (CAMERA.height, CAMERA.width)
    assert check_frame(np.full(shape, 7, np.uint8), shape, 2.0).startswith("frame is blank")
    assert "not a numpy array" in check_frame([1, 2], shape, 2.0)
    assert "2-D uint8" in check_frame(np.zeros(shape, np.int16), shape, 2.0)
    assert "differs" in check_frame(np.zeros((4, 4), np.uint8), shape, 2.0)
    assert check_frame(frames_left_sample(), shape, 2.0) is None


def frames_left_sample() -> np.ndarray:
    return render(pose_at(0))[0]


# ------------------------------------------------------------------------------------------ camera, stereo
def test_camera_projection_round_trip() -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform([-5, -2, 2], [5, 2, 50], size=(100, 3))
    uv, depth = CAMERA.project(points)
    np.testing.assert_allclose(CAMERA.backproject(uv, depth), points, atol=1e-9)
    disparity = CAMERA.project(points)[0][:, 0] - CAMERA.project_right(points)[:, 0]
    np.testing.assert_allclose(disparity, CAMERA.disparity_from_depth(depth))
    np.testing.assert_allclose(CAMERA.depth_from_disparity(disparity), depth)
    assert np.isnan(CAMERA.project(np.array([[0.0, 0.0, -1.0]]))[0]).all()
    assert not CAMERA.in_image(np.array([[np.nan, 3.0], [-1.0, 3.0]])).any()
    with pytest.raises(ValueError, match="baseline"):
        StereoCamera(fx=1, fy=1, cx=0, cy=0, baseline=0, width=4, height=4)
    with pytest.raises(ValueError, match="2 pixels but 1 depths"):
        CAMERA.backproject(np.zeros((2, 2)), np.ones(1))


def test_grid_bucketing_keeps_the_best_per_cell() -> None:
    points = np.array([[1, 1], [2, 2], [3, 3], [60, 1], [61, 2]], dtype=np.float32)
    scores = np.array([1.0, 5.0, 3.0, 2.0, 4.0])
    keep = bucket_by_grid(points, scores, width=100, height=10, rows=1, cols=2, per_cell=2)
    assert list(keep) == [1, 4, 2, 3]
    assert len(bucket_by_grid(np.zeros((0, 2)), np.zeros(0), 10, 10, 2, 2, 3)) == 0


@pytest.mark.parametrize("detector", ["fast", "orb"])
def test_stereo_triangulation_matches_rendered_depth(detector: str) -> None:
    left, depth = render(pose_at(3))
    right, _ = render(pose_at(3), right=True)
    extractor = OrbExtractor(FeatureConfig(detector=detector, max_features=800))
    features = extract_stereo_features(left, right, CAMERA, extractor)
    assert len(features) > 150
    px = np.round(features.keypoints).astype(int)
    true_depth = depth[px[:, 1], px[:, 0]]
    relative = np.abs(features.points_cam[:, 2] - true_depth) / true_depth
    assert np.median(relative) < 0.01 and np.mean(relative < 0.05) > 0.9
    assert features.points_cam[:, 2].max() <= 40 * CAMERA.baseline + 1e-6  # the near-point limit


def test_feature_config_rejects_unknown_detector() -> None:
    with pytest.raises(ValueError, match="detector must be"):
        FeatureConfig(detector="sift")


# ------------------------------------------------------------------------------------------ keyframe policy
def stats(**overrides: float) -> KeyframeStats:
    base = dict(frames_since_keyframe=3, tracked=400, reference_points=500, distance=2.0, rotation_deg=1.0)
    base.update(overrides)
    return KeyframeStats(**base)  # type: ignore[arg-type]


def test_keyframe_policy_reasons() -> None:
    policy = KeyframePolicy()
    assert policy.decide(stats()) is None
    assert policy.decide(stats(tracked=200)) == "tracked_fraction"
    assert policy.decide(stats(tracked=90, reference_points=120)) == "min_tracked"
    assert policy.decide(stats(tracked=140)) == "weak_tracking"  # < 30 % of 500
    assert policy.decide(stats(distance=12.0)) == "distance"
    assert policy.decide(stats(rotation_deg=20.0)) == "rotation"
    assert policy.decide(stats(frames_since_keyframe=25)) == "max_frames"
    assert policy.decide(stats(frames_since_keyframe=25, distance=0.0)) is None  # standing still
    # one frame after a keyframe (at a normal speed) only weak tracking inserts another
    assert policy.decide(stats(frames_since_keyframe=1, tracked=200, distance=1.0)) is None
    assert policy.decide(stats(frames_since_keyframe=1, distance=1.0, rotation_deg=20.0)) is None
    assert policy.decide(stats(frames_since_keyframe=1, tracked=10, distance=1.0)) == "weak_tracking"
    assert policy.decide(stats(frames_since_keyframe=1, tracked=90, reference_points=120, distance=1.0)) \
        == "min_tracked"
    assert policy.decide(stats(frames_since_keyframe=0, tracked=10)) is None
    # at speed (>= 1.5 m per frame) a thinning reference is renewed at once, the next frame already
    assert policy.decide(stats(frames_since_keyframe=1, tracked=180, distance=2.5)) == "min_tracked"
    assert policy.decide(stats(frames_since_keyframe=1, tracked=240, distance=2.5)) == "tracked_fraction"
    assert policy.decide(stats(frames_since_keyframe=1, tracked=180, distance=1.0)) is None
    with pytest.raises(ValueError, match="tracked_fraction"):
        KeyframePolicy(tracked_fraction=1.5)
    with pytest.raises(ValueError, match="weak_fraction"):
        KeyframePolicy(weak_fraction=0.8)
    with pytest.raises(ValueError, match="min_frames"):
        KeyframePolicy(min_frames=5, max_frames=2)


def test_thumbnail_is_normalised_and_flat_image_is_zero() -> None:
    thumb = make_thumbnail(frames_left_sample())
    assert thumb.dtype == np.float32 and abs(float(thumb.mean())) < 1e-4
    assert not make_thumbnail(np.full((100, 300), 9, np.uint8)).any()


# -------------------------------------------------------------------------------------------- evaluation
def random_trajectory(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        step = np.eye(4)
        step[:3, :3] = cv2.Rodrigues(rng.normal(scale=0.02, size=3))[0]
        step[:3, 3] = [rng.normal(scale=0.1), rng.normal(scale=0.05), 1.0]
        poses[i] = poses[i - 1] @ step
    return poses


def test_umeyama_recovers_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    source = rng.normal(size=(50, 3))
    rotation = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
    target = 2.5 * source @ rotation.T + np.array([1.0, -2.0, 3.0])
    r, t, s = umeyama_alignment(source, target, with_scale=True)
    np.testing.assert_allclose(r, rotation, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 3.0], atol=1e-9)
    assert s == pytest.approx(2.5)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_alignment(source[:2], target[:2])


def test_ate_matches_evo() -> None:
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    gt = random_trajectory(60, seed=1)
    noise = random_trajectory(60, seed=2)
    estimate = gt.copy()
    estimate[:, :3, 3] += 0.05 * (noise[:, :3, 3] - np.arange(60)[:, None] * [0, 0, 1.0])
    transform = np.eye(4)
    transform[:3, :3] = cv2.Rodrigues(np.array([0.1, 0.4, -0.2]))[0]
    transform[:3, 3] = [5.0, -1.0, 2.0]
    estimate = transform @ estimate  # an arbitrary rigid offset that the alignment must remove

    ours = absolute_trajectory_error(estimate, gt, align=True)
    traj_ref, traj_est = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(estimate))
    traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert ours.rmse == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    assert ours.max == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), rel=1e-6)
    assert absolute_trajectory_error(estimate, gt, align=False).rmse > 1.0

    rpe = metrics.RPE(metrics.PoseRelation.translation_part, 2, metrics.Unit.frames, all_pairs=True)
    rpe.process_data((PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(estimate))))
    np.testing.assert_allclose(relative_pose_errors(estimate, gt, delta=2)[0], rpe.error, rtol=1e-6)


def test_drift_and_relative_errors_of_a_scaled_trajectory() -> None:
    gt = random_trajectory(40, seed=4)
    estimate = gt.copy()
    estimate[:, :3, 3] *= 1.02  # 2 % too long: end-point drift = 2 % of the distance from the origin
    expected = 2.0 * np.linalg.norm(gt[-1, :3, 3]) / path_length(gt)
    assert endpoint_drift_percent(estimate, gt) == pytest.approx(expected, rel=1e-6)
    trans, rot = relative_pose_errors(estimate, gt, delta=1)
    assert len(trans) == 39 and np.all(rot < 1e-5)
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(trans, 0.02 * steps, rtol=1e-6)
    segments = segment_errors(estimate, gt, lengths=(5.0, 500.0))
    assert list(segments) == [5.0] and segments[5.0][0] == pytest.approx(2.0, rel=0.1)
    with pytest.raises(ValueError, match="40 poses but ground truth has 39"):
        absolute_trajectory_error(estimate, gt[:-1])


def fast_pose(i: int, step: float) -> np.ndarray:
    """``pose_at`` driven at ``step`` metres per frame from the first frame on (a start at speed)."""
    pose = pose_at(i)
    pose[2, 3] = step * i
    return pose


@pytest.mark.parametrize("step", [2.0, 3.0])
def test_a_start_at_speed_needs_no_motion_prior(step: float) -> None:
    """The first frame after initialisation has no velocity (the prediction is "standing still"): the
    prior-free check (ORB matching over the whole image, KLT re-seeded from it) must find the true motion,
    not a fraction of it."""
    tracker = Tracker(CAMERA)
    poses = [fast_pose(i, step) for i in range(2)]
    pairs = [(render(p)[0], render(p, right=True)[0]) for p in poses]
    tracker.initialise(*pairs[0], pose=poses[0])
    outcome = tracker.track(*pairs[1])
    assert outcome.state is TrackingState.OK, outcome.warnings
    error = np.linalg.inv(poses[1]) @ outcome.pose
    assert np.linalg.norm(error[:3, 3]) < 0.05 * step, (outcome.pose[:3, 3], outcome.warnings)


# ------------------------------------------------------------------------------------ fast motion: scale
def test_scale_binned_klt_follows_patches_that_grew() -> None:
    """A view 30 % closer (the patches grow by 1.3): plain KLT slides off most points even when seeded at
    the true position, the scale-compensated one lands on them."""
    source = TEXTURE[100:100 + CAMERA.height, 200:200 + CAMERA.width].astype(np.uint8)
    ratio, centre = 1.3, np.array([256.0, 88.0])
    warp = np.array([[ratio, 0.0, (1 - ratio) * centre[0]], [0.0, ratio, (1 - ratio) * centre[1]]])
    target = cv2.warpAffine(source, warp, (CAMERA.width, CAMERA.height), flags=cv2.INTER_LINEAR)
    grid = np.stack(np.meshgrid(np.arange(180, 340, 16.0), np.arange(50, 130, 16.0)), axis=-1).reshape(-1, 2)
    truth = ratio * grid + (1 - ratio) * centre
    params = dict(winSize=(21, 21), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))
    scale = np.full(len(grid), ratio)

    def on_target(step: float) -> int:
        tracked, ok = track_scale_binned(source, target, grid, truth, scale, params, step, 6)
        return int((ok & (np.linalg.norm(tracked - truth, axis=1) < 0.5)).sum())

    plain, scaled = on_target(0.0), on_target(0.1)
    assert scaled >= 0.9 * len(grid), (plain, scaled, len(grid))
    assert plain < 0.6 * scaled, (plain, scaled)
    empty = track_scale_binned(source, target, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), params, 0.1, 6)
    assert empty[0].shape == (0, 2) and empty[1].shape == (0,)


# ------------------------------------------------------------------------ road texture: shear and stretch
def test_affine_klt_follows_sheared_road_patches() -> None:
    """Road texture ahead of a car moving forward: each patch stretches vertically and shears sideways
    (here 25 % and 0.2). Plain KLT, seeded at the true positions, slides off most points; with the warp
    predicted from the guesses (one affine per cell) it lands on them."""
    source = TEXTURE[100:100 + CAMERA.height, 200:200 + CAMERA.width].astype(np.uint8)
    linear, centre = np.array([[1.05, 0.2], [0.0, 1.25]]), np.array([256.0, 88.0])
    warp = np.column_stack([linear, centre - linear @ centre])
    target = cv2.warpAffine(source, warp, (CAMERA.width, CAMERA.height), flags=cv2.INTER_LINEAR)
    grid = np.stack(np.meshgrid(np.arange(190, 330, 12.0), np.arange(55, 125, 12.0)), axis=-1).reshape(-1, 2)
    truth = grid @ linear.T + warp[:, 2]
    params = dict(winSize=(21, 21), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))
    plain_out, plain_ok, _ = cv2.calcOpticalFlowPyrLK(
        source, target, grid.astype(np.float32).reshape(-1, 1, 2), truth.astype(np.float32).reshape(-1, 1, 2),
        **params)
    plain_on = np.linalg.norm(plain_out.reshape(-1, 2) - truth, axis=1) < 0.5
    plain = int((plain_ok.ravel().astype(bool) & plain_on).sum())
    tracked, ok = track_affine_cells(source, target, grid, truth, params)
    affine = int((ok & (np.linalg.norm(tracked - truth, axis=1) < 0.5)).sum())
    assert affine >= 0.9 * len(grid), (plain, affine, len(grid))
    assert plain < 0.6 * affine, (plain, affine)
    empty = track_affine_cells(source, target, np.zeros((0, 2)), np.zeros((0, 2)), params)
    assert empty[0].shape == (0, 2) and empty[1].shape == (0,)


def test_far_points_pin_the_rotation_despite_their_depth_errors() -> None:
    """Near points only on the road (low in the image, one plane, 1 px noise) plus far points whose stereo
    depths err by up to 20 %: weighted by their depth uncertainty, the far points cut the rotation error
    several times over the road alone, and cost less translation than when their depths are taken as
    exact."""
    rng = np.random.default_rng(5)
    K = np.array([[718.0, 0.0, 607.0], [0.0, 718.0, 185.0], [0.0, 0.0, 1.0]])
    fb = 718.0 * 0.54
    road_z = rng.uniform(8.0, 20.0, 150)
    road = np.column_stack([rng.uniform(-4.0, 1.0, 150), np.full(150, 1.65), road_z])
    far_z = rng.uniform(25.0, 60.0, 150)
    far = np.column_stack([rng.uniform(-0.6, 0.6, 150) * far_z, rng.uniform(-0.25, 0.05, 150) * far_z, far_z])
    truth = np.eye(4)
    truth[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(0.5), 0.0]))[0]
    truth[:3, 3] = [0.02, 0.0, -1.0]
    points = np.vstack([road, far])
    cam = points @ truth[:3, :3].T + truth[:3, 3]
    seen = cam[:, :2] / cam[:, 2:] * [718.0, 718.0] + [607.0, 185.0] + rng.normal(0.0, 1.0, (300, 2))
    noisy = points.copy()
    noisy[150:] *= rng.uniform(0.8, 1.2, 150)[:, None]  # far depths 20 % off at most
    noisy[:150] *= rng.normal(1.0, 0.01, 150)[:, None]

    def errors(config: PoseRefineConfig, count: int = 300) -> tuple[float, float]:
        """(rotation error deg, translation error cm) of the refined pose on the first ``count`` points."""
        pose, _ = refine_pose(np.eye(4), noisy[:count], seen[:count], K, fb, config)
        rotation = float(np.degrees(np.linalg.norm(cv2.Rodrigues(pose[:3, :3] @ truth[:3, :3].T)[0])))
        return rotation, 100.0 * float(np.linalg.norm(pose[:3, 3] - truth[:3, 3]))

    weighted = errors(PoseRefineConfig())
    road_only = errors(PoseRefineConfig(), count=150)
    exact = errors(PoseRefineConfig(disparity_sigma_px=1e-4, outlier=1e9, huber=1e9))
    # seed 5: 0.011 deg / 1.1 cm; road only 0.071 deg / 0.8 cm; far depths taken as exact 0.013 deg / 1.6 cm
    assert weighted[0] < 0.3 * road_only[0], (weighted, road_only)
    assert weighted[1] < 0.75 * exact[1], (weighted, exact)


@pytest.mark.parametrize("step", [2.0, 3.0])
def test_a_drive_at_speed_is_tracked_frame_after_frame(step: float) -> None:
    """Ten frames at 2-3 m per frame on the synthetic street: every frame tracked, the last within 0.1 m
    (main, without scale-compensated KLT and fresh references at speed: 0.16 m at 2 m/frame, 2 of 10 frames
    lost at 3 m/frame; now 0.04 and 0.03 m)."""
    poses = [fast_pose(i, step) for i in range(10)]
    system = SlamSystem(CAMERA)
    results = [system.process(i, 0.1 * i, render(p)[0], render(p, right=True)[0]) for i, p in enumerate(poses)]
    assert all(r.state is TrackingState.OK for r in results), [r.warnings for r in results]
    error = np.linalg.inv(poses[-1]) @ results[-1].pose
    assert np.linalg.norm(error[:3, 3]) < 0.1, (results[-1].pose[:3, 3], poses[-1][:3, 3])


# ---------------------------------------------------------------------------- low texture: the last resort
KITTI_LIKE = StereoCamera(fx=718.0, fy=718.0, cx=607.0, cy=185.0, baseline=0.54, width=1241, height=376)


def test_a_few_inlier_last_resort_is_solved_again_without_the_prior() -> None:
    """A KLT pose with too few inliers is kept as the last resort only after PnP is solved again without
    the prior. Here 28 of 80 tracks are right (10-20 m away, all in a band: weak geometry) and the pose the
    prior-seeded RANSAC handed over is 20 cm / 0.7 deg off yet explains 23 of them within 3 px and lies
    within the prior's 0.3 m / 2 deg gate: the rule before this one kept it, as it kept synthetic 00's
    frame 2707 at 22 cm off. The last resort must be the true pose, and nothing when the prior disagrees."""
    camera = KITTI_LIKE
    rng = np.random.default_rng(7)
    depth = rng.uniform(10, 20, 28)
    right = np.column_stack([rng.uniform(-0.4, 0.4, 28) * depth, rng.uniform(-0.1, 0.1, 28) * depth, depth])
    slid = np.column_stack([rng.uniform(-6, 6, 52), rng.uniform(-1, 1, 52), rng.uniform(8, 25, 52)])
    points = np.concatenate([right, slid])

    def pose(yaw_deg: float, x: float, z: float = 0.45) -> np.ndarray:
        transform = np.eye(4)
        transform[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
        transform[:3, 3] = [x, 0.0, z]
        return transform

    def seen_from(camera_pose: np.ndarray, where: np.ndarray) -> np.ndarray:
        cam_from_ref = np.linalg.inv(camera_pose)
        return camera.project(where @ cam_from_ref[:3, :3].T + cam_from_ref[:3, 3])[0]

    truth, wrong, prior = pose(3.0, 0.02), pose(2.3, 0.22), pose(3.0, 0.02, 0.5)
    pixels = np.concatenate([
        seen_from(truth, right) + rng.normal(0, 0.3, (28, 2)),
        np.column_stack([rng.uniform(0, camera.width, 52), rng.uniform(0, camera.height, 52)]),  # slid off
    ])
    features = StereoFeatures(camera.project(points)[0].astype(np.float32), np.zeros((80, 32), np.uint8),
                              points, camera.fx * camera.baseline / points[:, 2])
    tracker = Tracker(camera)
    tracker.set_reference(np.eye(4), features, np.zeros((camera.height, camera.width), np.uint8))
    tracker._velocity_known = True
    wrong_inliers = np.linalg.norm(pixels - seen_from(wrong, points), axis=1) <= 3.0
    assert 15 <= wrong_inliers.sum() < 28  # enough for the old rule, fewer than the truth explains

    def last_resort(expected: np.ndarray):
        weak = tracker._gated("klt", wrong, wrong_inliers, points, pixels, expected, 1.0, np.arange(80))
        assert weak.failure is not None  # too few inliers for a pose of its own
        return weak.last_resort

    kept = last_resort(prior)
    assert kept is not None and kept.inliers >= 28, None if kept is None else kept.inliers
    error = np.linalg.inv(truth) @ kept.pose
    assert np.linalg.norm(error[:3, 3]) < 0.02, error
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(error[:3, :3])[0])) < 0.1, error
    assert last_resort(pose(3.0, 0.02, 1.5)) is None  # the prior 1 m away disagrees: no last resort
