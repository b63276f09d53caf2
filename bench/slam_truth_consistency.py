"""Does a clip's ground truth agree with its images? Per keyframe step, what the tracks say against the truth.

For every pair of consecutive keyframes the front end hands the back end its KLT tracks (the previous
keyframe's near points, ``extra["tracked_from"]``, and far points, ``extra["far_tracked_from"]``). Their
epipolar geometry fixes the relative rotation (and the direction of travel) whatever the points' depths.
This tool fits the rotation with the truth's direction of travel (``--free-direction``: both, 5 degrees of
freedom; Huber at 1 px, started at the truth) and prints per step: the median distance of the tracks from
their epipolar lines at the true motion and at the fitted one, and the fitted motion's rotation (and
direction) against the truth. Where the truth fits the tracks about as well as the best motion does
(median ~0.2-0.6 px on KITTI), truth and images agree; where it is several times worse, no estimator that
follows its images can match the truth there.

It also lists the runs of frames over which the truth repeats one frame-to-frame rotation (KITTI 06's frames
0-11: to 0.0005 deg, where measured steps differ by ~0.05 deg): a constant-velocity fill, not a measurement.

It then chains an *image-consistent* trajectory (the fitted motions at the truth's step lengths) and prints
its end-point drift: the drift an estimator would show that agreed with its tracks exactly and knew the
scale. Last, per step, the yaw error of the local BA's relative pose at insertion
(what the pose graph takes) with and without the far points, against the truth and against the fit, and
the same check on tracks that owe nothing to the front end (plain KLT from a zero-motion start with a
forward-backward check, and OpenCV's five-point RANSAC on them).

    python -m bench.slam_truth_consistency --sequence 06 [--tracker fast|accurate] [--free-direction] [--out FILE]

Front end alone (no back end process): the local BA runs in this process on the same keyframes, as in
``bench/bench_local_ba.py``. Writes a markdown table (default: printed only).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from services.slam.evaluation import endpoint_drift_percent
from services.slam.keyframes import Keyframe
from services.slam.local_mapping import LocalMapper, LocalMappingConfig, epipolar_distance_px

REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class StepConsistency:
    """One keyframe step: tracks, their epipolar distance (median px) at the truth and at the fitted motion,
    and the fitted motion against the truth (rotation vector in the camera frame, deg: x pitch, y yaw, z
    roll; direction of travel, unit vector difference)."""

    tracks: int
    median_px_truth: float
    median_px_fit: float
    rotation_deg: np.ndarray
    direction: np.ndarray
    fitted: np.ndarray  # the fitted relative pose, inv(pose_a) @ pose_b, the truth's length


def _perturbed(start: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``start`` (a relative pose, b in a) with its rotation turned by ``x[:3]`` (rotation vector, in a's
    frame) and its direction of travel moved by ``x[3:]`` (then renormalised to the start's length)."""
    pose = start.copy()
    pose[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix() @ start[:3, :3]
    length = np.linalg.norm(start[:3, 3])
    direction = start[:3, 3] / length + x[3:]
    pose[:3, 3] = direction / np.linalg.norm(direction) * length
    return pose


def fit_relative_motion(pixels_a: np.ndarray, pixels_b: np.ndarray, K: np.ndarray, start: np.ndarray,
                        free_direction: bool = False) -> np.ndarray:
    """The relative pose (b in a, 4x4) whose epipolar geometry best fits the tracks ``pixels_a -> pixels_b``:
    the rotation, and with ``free_direction`` the direction of travel too (the length stays the start's),
    Huber at 1 px so a few slipped tracks do not decide it. With the direction held at the start's the fit
    is well posed even on a highway, where the direction of travel trades against yaw (KITTI 01: a free
    direction wandered by up to 0.8 rad on frames 0-32)."""
    def residuals(x: np.ndarray) -> np.ndarray:
        full = x if free_direction else np.r_[x, 0.0, 0.0, 0.0]
        return epipolar_distance_px(pixels_a, pixels_b, np.linalg.inv(_perturbed(start, full)), K)

    solution = least_squares(residuals, np.zeros(6 if free_direction else 3), loss="huber", f_scale=1.0)
    return _perturbed(start, solution.x if free_direction else np.r_[solution.x, 0.0, 0.0, 0.0])


def step_tracks(reference: Keyframe, keyframe: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    """(pixels in ``reference``, pixels in ``keyframe``) of the near and far KLT tracks the front end handed
    over from ``reference`` into ``keyframe`` (empty when it handed none from that reference)."""
    old, new = [np.zeros((0, 2))], [np.zeros((0, 2))]
    tracked = keyframe.extra.get("tracked_from")
    if tracked is not None and tracked[0] == reference.id:
        old.append(np.asarray(reference.keypoints, np.float64)[np.asarray(tracked[1], np.int64)])
        new.append(np.asarray(tracked[2], np.float64).reshape(-1, 2))
    far_tracked, far = keyframe.extra.get("far_tracked_from"), reference.extra.get("far")
    if far_tracked is not None and far is not None and far_tracked[0] == reference.id:
        old.append(np.asarray(far[0], np.float64).reshape(-1, 2)[np.asarray(far_tracked[1], np.int64)])
        new.append(np.asarray(far_tracked[2], np.float64).reshape(-1, 2))
    return np.concatenate(old), np.concatenate(new)


def step_consistency(pixels_a: np.ndarray, pixels_b: np.ndarray, K: np.ndarray, truth: np.ndarray,
                     free_direction: bool = False) -> StepConsistency:
    """How well the true relative pose ``truth`` (b in a) fits the tracks, against the best fit."""
    fitted = fit_relative_motion(pixels_a, pixels_b, K, truth, free_direction)
    rotation = Rotation.from_matrix(truth[:3, :3].T @ fitted[:3, :3]).as_rotvec()
    direction = fitted[:3, 3] / np.linalg.norm(fitted[:3, 3]) - truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    return StepConsistency(
        len(pixels_a),
        float(np.median(epipolar_distance_px(pixels_a, pixels_b, np.linalg.inv(truth), K))),
        float(np.median(epipolar_distance_px(pixels_a, pixels_b, np.linalg.inv(fitted), K))),
        np.degrees(rotation), direction, fitted)


def plain_tracks(image_a: np.ndarray, image_b: np.ndarray, max_corners: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """Tracks from image a to b that owe nothing to the front end: Shi-Tomasi corners, pyramidal KLT from a
    zero-motion start, kept where tracking back lands within 0.3 px of the start."""
    import cv2

    corners = cv2.goodFeaturesToTrack(image_a, max_corners, 0.01, 8)
    forward, ok, _ = cv2.calcOpticalFlowPyrLK(image_a, image_b, corners, None, winSize=(21, 21), maxLevel=4)
    back, ok_back, _ = cv2.calcOpticalFlowPyrLK(image_b, image_a, forward, None, winSize=(21, 21), maxLevel=4)
    keep = (ok[:, 0] == 1) & (ok_back[:, 0] == 1) & (np.linalg.norm(back - corners, axis=2)[:, 0] < 0.3)
    return corners[keep, 0].astype(np.float64), forward[keep, 0].astype(np.float64)


def five_point_rotation_deg(pixels_a: np.ndarray, pixels_b: np.ndarray, K: np.ndarray,
                            truth: np.ndarray) -> np.ndarray:
    """Rotation vector (deg, camera frame) of OpenCV's five-point RANSAC motion (0.5 px) against ``truth``."""
    import cv2

    essential, inliers = cv2.findEssentialMat(pixels_a, pixels_b, K, cv2.RANSAC, 0.999, 0.5)
    _, b_from_a, _, _ = cv2.recoverPose(essential, pixels_a, pixels_b, K, mask=inliers)
    return np.degrees(Rotation.from_matrix(truth[:3, :3].T @ b_from_a.T).as_rotvec())


def repeated_truth_runs(truth: np.ndarray, tolerance_deg: float = 0.002, min_steps: int = 4) -> list[tuple[int, int]]:
    """(first frame, last frame) of each run of at least ``min_steps`` frame-to-frame steps whose true
    rotations agree within ``tolerance_deg`` on every axis: a truth that repeats one motion that exactly is a
    fill (constant velocity), not a measurement; a car's measured steps differ by ~0.01-0.05 deg (KITTI 06)."""
    steps = np.array([np.degrees(Rotation.from_matrix((np.linalg.inv(a) @ b)[:3, :3]).as_rotvec())
                      for a, b in zip(truth[:-1], truth[1:])])
    same = np.r_[False, np.all(np.abs(np.diff(steps, axis=0)) <= tolerance_deg, axis=1)]  # step i repeats i - 1
    runs, start = [], None
    for i, repeat in enumerate(np.r_[same, False]):
        if repeat and start is None:
            start = i - 1
        elif not repeat and start is not None:
            if i - start >= min_steps:
                runs.append((start, i))  # steps start .. i - 1 join frames start .. i
            start = None
    return runs


def chain(first: np.ndarray, relatives: list[np.ndarray]) -> np.ndarray:
    """(N + 1, 4, 4) poses: ``first`` composed with each relative pose in turn."""
    poses = [first]
    for relative in relatives:
        poses.append(poses[-1] @ relative)
    return np.array(poses)


def image_consistent_trajectory(truth: np.ndarray, fitted: list[np.ndarray]) -> np.ndarray:
    """The keyframe trajectory the tracks describe: ``fitted`` relative poses (each already at its true step
    length) chained from the first true pose."""
    if len(fitted) != len(truth) - 1:
        raise ValueError(f"need one fitted step per pair of poses, got {len(fitted)} for {len(truth)} poses")
    return chain(truth[0], fitted)


def yaw_error_deg(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Yaw (rotation about the camera's y axis, deg) of ``estimate`` against ``reference``, relative poses."""
    return float(np.degrees(Rotation.from_matrix(reference[:3, :3].T @ estimate[:3, :3]).as_rotvec()[1]))


def ba_relatives(keyframes: list[Keyframe], calibration: tuple[float, ...], config: LocalMappingConfig) -> list:
    """The local BA's relative pose of each consecutive pair at the second's insertion (what the pose graph
    takes), or None where the chain restarts."""
    mapper = LocalMapper(*calibration, config)
    out = []
    for prev, kf in zip([None, *keyframes[:-1]], keyframes):
        chained = prev is not None and kf.prev_id == prev.id
        mapper.insert(kf, np.linalg.inv(prev.pose) @ kf.pose if chained else None)
        if prev is not None:
            out.append(mapper.relative(prev.id, kf.id) if chained else None)
    return out


def report(sequence: str, tracker: str, free_direction: bool = False) -> str:
    from services.slam.system import SlamConfig, run_sequence
    from services.slam.tracking import TrackerConfig
    from shared.kitti import KittiSequence

    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared")) / "data" / "kitti-mini"
    seq = KittiSequence.open(root, sequence)
    run = run_sequence(seq, progress=False, config=SlamConfig(tracker=TrackerConfig.preset(tracker)))
    cam = seq.calibration
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    position = {int(f): i for i, f in enumerate(seq.frame_indices)}
    truth = np.array([seq.ground_truth[position[kf.frame_index]] for kf in run.keyframes])
    calibration = (cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline)
    with_far = ba_relatives(run.keyframes, calibration, LocalMappingConfig())
    without = ba_relatives(run.keyframes, calibration, LocalMappingConfig(far_points=False))
    lines = [f"KITTI {sequence} clip, {tracker} preset: `python -m bench.slam_truth_consistency --sequence "
             f"{sequence} --tracker {tracker}{' --free-direction' if free_direction else ''}`", "",
             "| step | frames | tracks | median px at truth / at fit | fit - truth: pitch / yaw / roll deg "
             "| direction x / y (1e-3) | BA yaw err vs truth, far on / off | vs fit, on / off "
             "| plain KLT: median px truth / fit, yaw fit - truth; 5-point yaw - truth |",
             "|---|---|---|---|---|---|---|---|---|"]
    fitted, yaw_errors = [], []
    for i, (a, b) in enumerate(zip(run.keyframes[:-1], run.keyframes[1:])):
        true_relative = np.linalg.inv(truth[i]) @ truth[i + 1]
        pixels_a, pixels_b = step_tracks(a, b)
        if len(pixels_a) < 20:
            fitted.append(true_relative)
            continue
        step = step_consistency(pixels_a, pixels_b, K, true_relative, free_direction)
        fitted.append(step.fitted)
        ba = [yaw_error_deg(r, true_relative) if r is not None else float("nan") for r in (with_far[i], without[i])]
        ba_fit = [yaw_error_deg(r, step.fitted) if r is not None else float("nan") for r in (with_far[i], without[i])]
        yaw_errors.append(ba + ba_fit)
        plain = plain_tracks(seq.read(position[a.frame_index])[0], seq.read(position[b.frame_index])[0])
        independent = step_consistency(*plain, K, true_relative)
        five_point = five_point_rotation_deg(*plain, K, true_relative)
        lines.append(f"| {i} | {a.frame_index}-{b.frame_index} | {step.tracks} | {step.median_px_truth:.2f} / "
                     f"{step.median_px_fit:.2f} | {' / '.join(f'{v:+.3f}' for v in step.rotation_deg)} | "
                     f"{step.direction[0] * 1e3:+.1f} / {step.direction[1] * 1e3:+.1f} | "
                     f"{ba[0]:+.3f} / {ba[1]:+.3f} | {ba_fit[0]:+.3f} / {ba_fit[1]:+.3f} | "
                     f"{independent.median_px_truth:.2f} / {independent.median_px_fit:.2f}, "
                     f"{independent.rotation_deg[1]:+.3f}; {five_point[1]:+.3f} |")
    frames = np.asarray(seq.frame_indices)
    runs = repeated_truth_runs(np.asarray(seq.ground_truth))
    lines += ["", "Runs of frames over which the truth repeats one frame-to-frame rotation to 0.002 deg (a fill, "
              "not a measurement): " + (", ".join(f"frames {frames[a]}-{frames[b]}" for a, b in runs) or "none")
              + "."]
    rms = np.sqrt(np.nanmean(np.square(yaw_errors), axis=0))
    lines += ["", f"BA yaw error per step, rms deg: against the truth {rms[0]:.3f} with the far points / {rms[1]:.3f} "
              f"without; against the tracks' fit {rms[2]:.3f} / {rms[3]:.3f}."]
    consistent = image_consistent_trajectory(truth, fitted)
    end = (np.linalg.inv(consistent[0]) @ consistent[-1])[:3, 3] - (np.linalg.inv(truth[0]) @ truth[-1])[:3, 3]
    lines += ["", f"Image-consistent keyframe trajectory (the fitted "
              f"{'rotations and directions' if free_direction else 'rotations, the true translations'}): "
              f"end-point drift {endpoint_drift_percent(consistent, truth):.2f} % of the keyframe path; end error "
              f"x {end[0] * 100:+.1f} / y {end[1] * 100:+.1f} / z {end[2] * 100:+.1f} cm (camera: x right, y down, "
              "z forward)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="06", help="kitti-mini clip: 06 (default) or 01")
    parser.add_argument("--tracker", default="fast", choices=["fast", "accurate"], help="tracker preset")
    parser.add_argument("--free-direction", action="store_true",
                        help="fit the direction of travel too (ill posed on a highway)")
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    text = report(args.sequence, args.tracker, args.free_direction)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
