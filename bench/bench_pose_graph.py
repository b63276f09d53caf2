"""Benchmark of the SLAM back end: pose-graph updates (ISAM2, LM batch) and loop verification.

Graph: a car drives square laps (60 m sides, rounded corners, a keyframe every 2 m) with a drifting front end
(1 % scale, heading bias); after the first lap, every few keyframes gets a loop to the same place in lap 1
(exact ground-truth relative pose), until ``--loops`` loops are in. Measured, as in the back end's use:

* ISAM2, one keyframe at a time: ``PoseGraph.add_keyframe`` (one ISAM2 update) per odometry keyframe, and
  per loop ``add_loop`` + ``optimise()`` (ISAM2 update + extra relinearisation updates + estimate of all
  poses as 4x4 arrays);
* LM batch: one ``optimise()`` of the whole graph from the front-end poses;
* loop verification per candidate (``verify_loop_geometry``: ORB ratio matching + PnP-RANSAC + refinement)
  on a synthetic pair with ~2000 features, for a true revisit and for a wrong place.

Usage: ``.venv/bin/python -m bench.bench_pose_graph [--keyframes 5000 --loops 250 --reps 30]``
Writes ``bench/results/pose-graph-<date>.md`` and prints the same table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.metadata
import platform
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from services.slam.loop_closing import LoopConfig, camera_matrix, verify_loop_geometry
from services.slam.pose_graph import PoseGraph, PoseGraphConfig
from shared.camera import StereoCamera

REPO_ROOT = Path(__file__).resolve().parents[1]

CAMERA = StereoCamera(fx=718.856, fy=718.856, cx=607.19, cy=185.22, baseline=0.5371, width=1241, height=376)
WIDTH, HEIGHT = 1241, 376


def yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    return T


def lap_steps(spacing: float = 2.0, side: float = 60.0, radius: float = 10.0) -> list[np.ndarray]:
    """Relative 4x4 steps of one square lap with rounded right-hand corners."""
    steps = []
    for length, turn in [(side, 0.0), (np.pi / 2 * radius, np.pi / 2)] * 4:
        n = max(1, int(round(length / spacing)))
        step = yaw(turn / n)
        step[2, 3] = length / n
        steps += [step] * n
    return steps


def synthetic_graph(n_keyframes: int, n_loops: int, seed: int = 0):
    """Ground truth, drifting front-end poses, per-step distances and loop pairs (a, b)."""
    rng = np.random.default_rng(seed)
    lap = lap_steps()
    gt, fe, dist = [np.eye(4)], [np.eye(4)], [0.0]
    for k in range(1, n_keyframes):
        step = lap[(k - 1) % len(lap)]
        gt.append(gt[-1] @ step)
        noisy = step.copy()
        noisy[:3, 3] *= 1.01
        noisy = noisy @ yaw(3e-4 + rng.normal(0.0, 2e-4))
        fe.append(fe[-1] @ noisy)
        dist.append(float(np.linalg.norm(noisy[:3, 3])))
    every = max(1, (n_keyframes - len(lap)) // n_loops)
    pairs = [(b % len(lap), b) for b in range(len(lap), n_keyframes, every)][:n_loops]
    return np.array(gt), np.array(fe), np.array(dist), pairs


def time_isam2(gt, fe, dist, pairs) -> dict:
    graph = PoseGraph(PoseGraphConfig(method="isam2"))
    loops_at = {b: a for a, b in pairs}
    odo_ms, loop_ms = [], []
    for k in tqdm(range(len(fe)), desc="ISAM2 keyframes", unit="kf", mininterval=1.0):
        t0 = time.perf_counter()
        graph.add_keyframe(k, fe[k], k - 1 if k else None, dist[k] if k else None)
        odo_ms.append((time.perf_counter() - t0) * 1e3)
        if k in loops_at:
            a = loops_at[k]
            t0 = time.perf_counter()
            graph.add_loop(a, k, np.linalg.inv(gt[a]) @ gt[k])
            graph.optimise()
            loop_ms.append((time.perf_counter() - t0) * 1e3)
    t0 = time.perf_counter()
    poses = graph.poses()
    extract_ms = (time.perf_counter() - t0) * 1e3
    return {"odo_ms": np.array(odo_ms), "loop_ms": np.array(loop_ms), "extract_ms": extract_ms,
            "poses": poses, "n_loops": len(loop_ms)}


def time_lm(gt, fe, dist, pairs) -> dict:
    graph = PoseGraph(PoseGraphConfig(method="lm"))
    for k in range(len(fe)):
        graph.add_keyframe(k, fe[k], k - 1 if k else None, dist[k] if k else None)
    for a, b in pairs:
        graph.add_loop(a, b, np.linalg.inv(gt[a]) @ gt[b])
    t0 = time.perf_counter()
    poses = graph.optimise()
    return {"lm_s": time.perf_counter() - t0, "poses": poses}


def ate(poses: dict, gt: np.ndarray) -> float:
    est = np.array([poses[k][:3, 3] for k in range(len(gt))])
    return float(np.sqrt(np.mean(np.sum((est - gt[:, :3, 3]) ** 2, axis=1))))


# ---- loop verification ----------------------------------------------------------------------------

def observation(points_w, desc, T_wc, rng, bit_p=0.03):
    """Keypoints, descriptors (bit noise) and noisy stereo points of what camera T_wc sees."""
    cam = (points_w - T_wc[:3, 3]) @ T_wc[:3, :3]
    z = cam[:, 2]
    uv = np.stack([CAMERA.fx * cam[:, 0] / z + CAMERA.cx, CAMERA.fy * cam[:, 1] / z + CAMERA.cy], axis=1)
    vis = (z > 1) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
    kps = uv[vis] + rng.normal(0, 0.5, (vis.sum(), 2))
    pts = cam[vis] * (1 + rng.normal(0, 0.01, (vis.sum(), 1)))
    flips = np.packbits(rng.random((vis.sum(), 256)) < bit_p, axis=1)
    return kps.astype(np.float32), desc[vis] ^ flips, pts.astype(np.float32)


def time_verification(reps: int, n_features: int = 2000, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    # landmarks in the view frustum of a camera at the origin, 5-40 m deep
    z = rng.uniform(5, 40, n_features * 2)
    u, v = rng.uniform(0, WIDTH, len(z)), rng.uniform(0, HEIGHT, len(z))
    pts = np.stack([(u - CAMERA.cx) / CAMERA.fx * z, (v - CAMERA.cy) / CAMERA.fy * z, z], axis=1)
    desc = rng.integers(0, 256, (len(z), 32), dtype=np.uint8)
    T_b = yaw(np.radians(3))
    T_b[:3, 3] = (0.5, 0.0, 1.5)
    a = observation(pts, desc, np.eye(4), rng)
    b = observation(pts, desc, T_b, rng)
    a, b = [tuple(x[:n_features] for x in obs) for obs in (a, b)]
    wrong_desc = rng.integers(0, 256, a[1].shape, dtype=np.uint8)
    K, config, matcher = camera_matrix(CAMERA), LoopConfig(), cv2.BFMatcher(cv2.NORM_HAMMING)
    out = {"features": len(a[0])}
    for name, cand_desc in (("true", a[1]), ("wrong", wrong_desc)):
        times, result = [], None
        for _ in tqdm(range(reps), desc=f"verify {name}", unit="pair", mininterval=1.0):
            t0 = time.perf_counter()
            result = verify_loop_geometry(b[0], b[1], a[2], cand_desc, K, config, matcher)
            times.append((time.perf_counter() - t0) * 1e3)
        out[name] = (np.array(times), result)
    return out


def stats(ms: np.ndarray) -> str:
    return f"{np.median(ms):.3f} | {np.percentile(ms, 95):.3f} | {ms.max():.3f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=5000)
    parser.add_argument("--loops", type=int, default=250)
    parser.add_argument("--reps", type=int, default=30, help="repetitions of each verification")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    cv2.setNumThreads(2)

    gt, fe, dist, pairs = synthetic_graph(args.keyframes, args.loops)
    isam = time_isam2(gt, fe, dist, pairs)
    print("LM batch ...", flush=True)
    lm = time_lm(gt, fe, dist, pairs)
    ver = time_verification(args.reps)
    diff = max(np.linalg.norm(isam["poses"][k][:3, 3] - lm["poses"][k][:3, 3]) for k in lm["poses"])
    fe_poses = {k: fe[k] for k in range(len(fe))}

    lines = [
        f"# Pose graph and loop verification benchmark ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"gtsam {importlib.metadata.version('gtsam')}, "
        f"OpenCV {cv2.__version__}; shared 2-core box, other jobs running.",
        f"Command: `.venv/bin/python -m bench.bench_pose_graph --keyframes {args.keyframes} "
        f"--loops {args.loops} --reps {args.reps}`",
        "",
        f"Graph: {args.keyframes} keyframes, {isam['n_loops']} loops (square laps, 2 m spacing, drifting "
        "front end); default PoseGraphConfig (Huber loops).",
        "",
        "| step | median ms | p95 ms | max ms |",
        "|---|---|---|---|",
        f"| ISAM2 odometry keyframe (add_keyframe) | {stats(isam['odo_ms'])} |",
        f"| ISAM2 loop (add_loop + optimise, incl. all poses as 4x4) | {stats(isam['loop_ms'])} |",
        f"| of which: all {args.keyframes} poses as 4x4 dict (poses()) | {isam['extract_ms']:.3f} | | |",
        f"| LM batch, whole graph from front-end poses (one run) | {lm['lm_s'] * 1e3:.1f} | | |",
        f"| verify true revisit ({ver['features']} features; {ver['true'][1].inliers} inliers) "
        f"| {stats(ver['true'][0])} |",
        f"| verify wrong place ({ver['features']} features; {ver['wrong'][1].matches} matches) "
        f"| {stats(ver['wrong'][0])} |",
        "",
        f"ISAM2 total: {isam['odo_ms'].sum() / 1e3:.2f} s odometry + "
        f"{isam['loop_ms'].sum() / 1e3:.2f} s loops.",
        f"ATE (not aligned, m): front end {ate(fe_poses, gt):.2f}, ISAM2 {ate(isam['poses'], gt):.3f}, "
        f"LM {ate(lm['poses'], gt):.3f}; largest ISAM2-LM position difference {diff:.4f} m.",
        f"Verification verdicts: true revisit {ver['true'][1].verified}, "
        f"wrong place {ver['wrong'][1].verified}.",
    ]
    report = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"pose-graph-{dt.date.today().isoformat()}.md"
    path.write_text(report)
    print(report)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
