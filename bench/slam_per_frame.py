"""Per-frame error table of the SLAM front end on a KITTI clip against its ground truth.

For every frame: the true and the estimated step length (metres moved since the previous frame), the step's
translation error (cm) and rotation error (degrees) against the true step, the absolute position error after
Sim(3) alignment of the whole run, the PnP inliers, which pose candidate won (``TrackOutcome.source``: "klt",
"descriptors", "klt-reseeded", "far", "klt-deep"), the tracking state and, on keyframes, why one was inserted.
This is the front end alone (no back end), so the errors are the tracker's own.

Usage: ``python -m bench.slam_per_frame --kitti <shared>/data/kitti-mini --sequence 01 [--out FILE]``
Writes a markdown table (default ``bench/results/slam-per-frame-<sequence>-<date>.md``) and prints it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
from pathlib import Path

import cv2
import numpy as np

from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent
from services.slam.keyframes import rotation_angle_deg
from services.slam.system import SlamConfig, SlamSystem
from shared.kitti import KittiSequence

REPO_ROOT = Path(__file__).resolve().parents[1]


def run_front_end(seq: KittiSequence, config: SlamConfig | None = None) -> tuple[np.ndarray, list[dict]]:
    """Track every frame of ``seq``; returns (poses (N, 4, 4), one dict per frame)."""
    system = SlamSystem(seq.calibration, config=config)
    outcomes: list = []
    track = system.tracker.track

    def recording_track(left: object, right: object):  # noqa: ANN202 - the tracker's own result type
        outcome = track(left, right)
        outcomes.append(outcome)
        return outcome

    system.tracker.track = recording_track  # type: ignore[method-assign]
    rows = []
    for i in range(len(seq)):
        left, right = seq.read(i)
        result = system.process(int(seq.frame_indices[i]), float(seq.timestamps[i]), left, right)
        outcome = outcomes[-1]
        rows.append({
            "frame": int(seq.frame_indices[i]),
            "pose": result.pose,
            "inliers": result.inliers,
            "source": outcome.source or ("init" if outcome.reinitialised else "-"),
            "state": result.state.value,
            "keyframe": "" if result.keyframe is None else result.keyframe.extra.get("reason", "yes"),
        })
    system.finish()
    return np.array([r["pose"] for r in rows]), rows


def per_frame_table(poses: np.ndarray, truth: np.ndarray, rows: list[dict]) -> list[str]:
    sim3 = absolute_trajectory_error(poses, truth, with_scale=True)
    aligned = sim3.scale * poses[:, :3, 3] @ sim3.rotation.T + sim3.translation
    lines = [
        "| frame | true step m | est step m | step error cm | step rot error deg | pitch / yaw / roll error deg "
        "| Sim(3) pos error m | inliers | candidate | state | keyframe |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, row in enumerate(rows):
        axes = np.zeros(3)
        if i == 0:
            true_step = est_step = step_cm = step_deg = 0.0
        else:
            rel_true = np.linalg.inv(truth[i - 1]) @ truth[i]
            rel_est = np.linalg.inv(poses[i - 1]) @ poses[i]
            error = np.linalg.inv(rel_true) @ rel_est
            true_step, est_step = float(np.linalg.norm(rel_true[:3, 3])), float(np.linalg.norm(rel_est[:3, 3]))
            step_cm, step_deg = 100.0 * float(np.linalg.norm(error[:3, 3])), rotation_angle_deg(error)
            axes = step_rotation_axes_deg(error)
        position_error = float(np.linalg.norm(aligned[i] - truth[i, :3, 3]))
        lines.append(
            f"| {row['frame']} | {true_step:.3f} | {est_step:.3f} | {step_cm:.1f} | {step_deg:.3f} | "
            f"{axes[0]:+.3f} / {axes[1]:+.3f} / {axes[2]:+.3f} | {position_error:.3f} | {row['inliers']} | "
            f"{row['source']} | {row['state']} | {row['keyframe']} |"
        )
    return lines


def step_rotation_axes_deg(error: np.ndarray) -> np.ndarray:
    """A step's rotation error (4x4 ``inv(true step) @ estimated step``) as a rotation vector in degrees
    about the camera's x, y, z axes: pitch, yaw, roll."""
    return np.degrees(cv2.Rodrigues(error[:3, :3])[0].ravel())


def step_errors(poses: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N - 1, 3) rotation errors (pitch, yaw, roll, degrees) and (N - 1, 3) translation errors (x
    sideways, y down, z forward, metres) of every frame-to-frame step."""
    rotations, translations = [], []
    for i in range(1, len(poses)):
        error = np.linalg.inv(np.linalg.inv(truth[i - 1]) @ truth[i]) @ (np.linalg.inv(poses[i - 1]) @ poses[i])
        rotations.append(step_rotation_axes_deg(error))
        translations.append(error[:3, 3])
    return np.array(rotations), np.array(translations)


def summary(poses: np.ndarray, truth: np.ndarray, rows: list[dict]) -> list[str]:
    se3 = absolute_trajectory_error(poses, truth)
    sim3 = absolute_trajectory_error(poses, truth, with_scale=True)
    keyframes = sum(1 for r in rows if r["keyframe"])
    not_ok = sum(1 for r in rows if r["state"] != "ok")
    return [
        f"Front end only: SE(3) ATE {se3.rmse:.3f} m, Sim(3) ATE {sim3.rmse:.3f} m (scale {sim3.scale:.3f}), "
        f"end-point drift {endpoint_drift_percent(poses, truth):.2f} %, {keyframes} keyframes, "
        f"{not_ok} frames not OK.",
        "",
    ] + axis_summary(poses, truth)


def axis_summary(poses: np.ndarray, truth: np.ndarray) -> list[str]:
    rotations, translations = step_errors(poses, truth)
    cm = 100.0 * translations
    return [
        "| per step | pitch deg | yaw deg | roll deg | x cm (sideways) | y cm (down) | z cm (forward) |",
        "|---|---|---|---|---|---|---|",
        "| mean | " + " | ".join(f"{v:+.3f}" for v in rotations.mean(axis=0)) + " | "
        + " | ".join(f"{v:+.2f}" for v in cm.mean(axis=0)) + " |",
        "| rms | " + " | ".join(f"{v:.3f}" for v in np.sqrt((rotations**2).mean(axis=0))) + " | "
        + " | ".join(f"{v:.2f}" for v in np.sqrt((cm**2).mean(axis=0))) + " |",
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kitti", required=True, help="KITTI odometry root (sequences/, poses/)")
    parser.add_argument("--sequence", required=True)
    parser.add_argument("--label", default="", help="a word for the heading (e.g. before / after)")
    parser.add_argument("--out", help="markdown file to write")
    args = parser.parse_args(argv)
    seq = KittiSequence.open(Path(args.kitti), args.sequence)
    if seq.ground_truth is None:
        raise SystemExit(f"sequence {args.sequence} has no ground truth poses")
    poses, rows = run_front_end(seq)
    truth = np.asarray(seq.ground_truth)
    heading = f"# SLAM front end per frame, KITTI {args.sequence} ({dt.date.today().isoformat()})"
    lines = [heading + (f" — {args.label}" if args.label else ""), "",
             f"Command: `python -m bench.slam_per_frame --kitti {args.kitti} --sequence {args.sequence}`; "
             f"load {os.getloadavg()[0]:.1f}.", ""]
    lines += summary(poses, truth, rows) + [""] + per_frame_table(poses, truth, rows)
    report = "\n".join(lines) + "\n"
    print(report)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(report)
        print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
