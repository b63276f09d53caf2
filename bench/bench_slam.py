"""Benchmark of the SLAM front end on the KITTI 06 clip (kitti-mini, frames 0-50): accuracy and speed.

For each feeding mode — back to back (as fast as the front end goes) and paced at the camera's 10 Hz — the
clip runs ``--runs`` times through :class:`~services.slam.system.SlamSystem` with the back end
(:class:`~services.slam.backend.BackendProcess`, pose graph + loop closing in its own process) running.
Measured per run: ATE (RMSE after SE(3) Umeyama alignment), end-point drift (% of the ground-truth path),
the front end's ms per frame (``SlamSystem.process``: tracking, keyframe decision and, on keyframes,
features + stereo + hand-off; PNG decoding excluded and reported apart), keyframes, frames not tracked OK.
Reported: medians over runs of each run's median / p95 ms, and all frames pooled.

Peer (optional, ``--orbslam3``): ORB-SLAM3 stereo through ``pyorbslam3`` (GPL-3.0, not a dependency: put it on
PYTHONPATH, e.g. ``pip install --no-deps --target /tmp/pyorbslam3_pkg pyorbslam3==0.1.1``) on the same frames.
It needs a DBoW2 vocabulary and the stock ORBvoc.txt cannot be downloaded here, so this script trains a small
one (k=10, L=3: 1000 words) on the clip's own ORB descriptors with binary k-medians and writes it, with a
KITTI stereo settings file, to a temporary folder outside the repository (derived from KITTI: not for commit).
A vocabulary trained on the test frames flatters place recognition, but the clip has no loop, so it only
serves ORB-SLAM3's tracking (it searches matches by vocabulary node).

Usage: ``.venv/bin/python -m bench.bench_slam [--runs 3] [--no-backend] [--orbslam3]``
Writes ``bench/results/slam-<date>.md`` and prints the same table.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent
from services.slam.system import SlamRun, run_sequence
from shared.kitti import KittiSequence

REPO_ROOT = Path(__file__).resolve().parents[1]


def kitti_mini() -> Path:
    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    path = root / "data" / "kitti-mini"
    if not path.is_dir():
        sys.exit(f"kitti-mini not found at {path}: set MOPP_SHARED or put the shared data at ../shared")
    return path


def one_run(seq: KittiSequence, rate_hz: float | None, with_backend: bool) -> tuple[SlamRun, dict]:
    backend = None
    if with_backend:
        from services.slam.backend import BackendProcess

        backend = BackendProcess(seq.calibration)
        backend.start()
    start = time.perf_counter()
    run = run_sequence(seq, backend=backend, progress=False, rate_hz=rate_hz)
    wall = time.perf_counter() - start
    gt = seq.ground_truth
    stats = {
        "ate": absolute_trajectory_error(run.poses, gt).rmse,
        "drift": endpoint_drift_percent(run.poses, gt),
        "median_ms": float(np.median(run.frame_ms)),
        "p95_ms": float(np.percentile(run.frame_ms, 95)),
        "keyframes": len(run.keyframes),
        "not_ok": sum(state.value != "ok" for state in run.states),
        "loops": sum(edge.kind == "loop" for edge in run.edges),
        "wall_s": wall,
        "backend_warnings": [w for i, w in run.warnings if i < 0 or "back end" in w],
    }
    return run, stats


def decode_ms(seq: KittiSequence, repeats: int = 10) -> float:
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        seq.read(i % len(seq))
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times))


def keyframe_split(runs: list[SlamRun]) -> tuple[float, float]:
    """Median ms of keyframe frames and of other frames, pooled over runs."""
    kf, other = [], []
    for run in runs:
        kf_frames = {kf.frame_index for kf in run.keyframes}
        for index, ms in zip(run.frame_indices, run.frame_ms):
            (kf if int(index) in kf_frames else other).append(ms)
    return float(np.median(kf)), float(np.median(other))


# ---------------------------------------------------------------------------------------- ORB-SLAM3 peer
def train_vocabulary(seq: KittiSequence, path: Path, k: int = 10, levels: int = 3, seed: int = 0) -> None:
    """Write a DBoW2 text vocabulary (TF-IDF, L1 scoring) trained by hierarchical binary k-medians.

    Format (DBoW2 ``TemplatedVocabulary::loadFromTextFile``): a header ``k L scoring weighting``, then one
    line per node in breadth-first order: ``parent_id is_leaf 32 descriptor bytes weight``.
    """
    orb = cv2.ORB_create(2000)
    per_image = []
    for i in range(len(seq)):
        _, descriptors = orb.detectAndCompute(seq.read(i)[0], None)
        per_image.append(np.unpackbits(descriptors, axis=1))
    bits = np.concatenate(per_image)
    image_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(per_image)])
    rng = np.random.default_rng(seed)

    def cluster(members: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        data = bits[members]
        centres = data[rng.choice(len(data), size=min(k, len(data)), replace=False)]
        for _ in range(8):
            distance = (data[:, None, :] != centres[None, :, :]).sum(axis=2)
            label = distance.argmin(axis=1)
            centres = np.array(
                [(data[label == c].mean(axis=0) >= 0.5) if np.any(label == c) else centres[c]
                 for c in range(len(centres))], dtype=np.uint8)  # fmt: skip
        return [(centres[c], members[label == c]) for c in range(len(centres))]

    lines, queue = [], [(0, np.arange(len(bits)), 0)]
    next_id = 1
    while queue:
        parent, members, depth = queue.pop(0)
        for centre, children in cluster(members):
            leaf = depth + 1 == levels or len(children) <= k
            weight = np.log(len(seq) / max(1, len(np.unique(image_of[children])))) if leaf else 0.0
            descriptor = " ".join(str(b) for b in np.packbits(centre))
            lines.append(f"{parent} {int(leaf)} {descriptor} {weight:.6f}")
            if not leaf:
                queue.append((next_id, children, depth + 1))
            next_id += 1
    path.write_text(f"{k} {levels} 0 0\n" + "\n".join(lines))  # no trailing newline: DBoW2 reads to EOF


def write_orbslam3_settings(seq: KittiSequence, path: Path) -> None:
    """ORB-SLAM3 settings in the legacy (pre-"File.version 1.0") format: its 1.0 parser segfaults when it
    prints a "Rectified" stereo camera, and its "PinHole" stereo wants a second, unrectified camera."""
    c = seq.calibration
    path.write_text(
        f"""%YAML:1.0
Camera.type: "PinHole"
Camera.fx: {c.fx}
Camera.fy: {c.fy}
Camera.cx: {c.cx}
Camera.cy: {c.cy}
Camera.k1: 0.0
Camera.k2: 0.0
Camera.p1: 0.0
Camera.p2: 0.0
Camera.width: {c.width}
Camera.height: {c.height}
Camera.fps: 10.0
Camera.bf: {c.fx * c.baseline}
Camera.RGB: 1
ThDepth: 40.0
ORBextractor.nFeatures: 2000
ORBextractor.scaleFactor: 1.2
ORBextractor.nLevels: 8
ORBextractor.iniThFAST: 20
ORBextractor.minThFAST: 7
Viewer.KeyFrameSize: 0.6
Viewer.KeyFrameLineWidth: 2.0
Viewer.GraphLineWidth: 1.0
Viewer.PointSize: 2.0
Viewer.CameraSize: 0.7
Viewer.CameraLineWidth: 3.0
Viewer.ViewpointX: 0.0
Viewer.ViewpointY: -100.0
Viewer.ViewpointZ: -0.1
Viewer.ViewpointF: 2000.0
"""
    )


def run_orbslam3(seq: KittiSequence, folder: Path, rate_hz: float | None) -> dict:
    import pyorbslam3

    slam = pyorbslam3.Slam(folder / "voc.txt", folder / "kitti.yaml", pyorbslam3.Sensor.STEREO)
    poses, times, not_ok = [], [], 0
    last = np.eye(4)
    t0 = time.perf_counter()
    for i in range(len(seq)):
        if rate_hz:
            delay = t0 + i / rate_hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        left, right = seq.read(i)
        start = time.perf_counter()
        result = slam.track_stereo(left, right, float(seq.timestamps[i]))
        times.append((time.perf_counter() - start) * 1e3)
        not_ok += not result.ok
        if result.pose_valid:
            last = np.asarray(result.pose_wc, dtype=np.float64)
        poses.append(last)
    slam.shutdown()
    poses = np.array(poses)
    gt = seq.ground_truth
    return {
        "ate": absolute_trajectory_error(poses, gt).rmse,
        "drift": endpoint_drift_percent(poses, gt),
        "median_ms": float(np.median(times)),
        "p95_ms": float(np.percentile(times, 95)),
        "not_ok": not_ok,
    }


def span(values: list[dict], key: str, fmt: str) -> str:
    """``median (min-max)`` of one statistic over runs."""
    xs = [v[key] for v in values]
    return f"{np.median(xs):{fmt}} ({min(xs):{fmt}}-{max(xs):{fmt}})"


def prepare_orbslam3(seq: KittiSequence, folder: Path) -> str | None:
    """Vocabulary + settings for the peer; returns why it cannot run, or None."""
    try:
        import pyorbslam3  # noqa: F401
    except ImportError as exc:
        return f"pyorbslam3 is not importable ({exc})"
    start = time.perf_counter()
    train_vocabulary(seq, folder / "voc.txt")
    write_orbslam3_settings(seq, folder / "kitti.yaml")
    print(f"ORB-SLAM3 vocabulary trained in {time.perf_counter() - start:.1f} s", flush=True)
    return None


def orbslam3_lines(rows: list[tuple[str, list[dict]]], problem: str | None) -> list[str]:
    if problem is not None:
        return ["", f"ORB-SLAM3 peer not run: {problem}."]
    lines = [
        "",
        "ORB-SLAM3 stereo (pyorbslam3 0.1.1, 2000 ORB x 8 levels, 1000-word vocabulary trained here on the "
        "clip; its own local-mapping and loop threads), same frames, runs interleaved with ours. Time: its "
        "`track_stereo` call per frame:",
        "",
        "| feeding | ATE m | drift % | median ms/frame | p95 ms/frame | frames not OK |",
        "|---|---|---|---|---|---|",
    ]
    for name, values in rows:
        lines.append(
            f"| {name} | {span(values, 'ate', '.3f')} | {span(values, 'drift', '.2f')} | "
            f"{span(values, 'median_ms', '.1f')} | {span(values, 'p95_ms', '.1f')} | "
            f"{np.median([v['not_ok'] for v in values]):.0f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    import tempfile

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per feeding mode")
    parser.add_argument("--no-backend", action="store_true", help="front end only")
    parser.add_argument("--orbslam3", action="store_true", help="also run ORB-SLAM3 (pyorbslam3) on the clip")
    args = parser.parse_args(argv)

    seq = KittiSequence.open(kitti_mini(), "06")
    modes = [("back to back", None), ("paced 10 Hz", 10.0)]
    ours: dict[str, list[dict]] = {name: [] for name, _ in modes}
    peer: dict[str, list[dict]] = {name: [] for name, _ in modes}
    frames: dict[str, list[np.ndarray]] = {name: [] for name, _ in modes}
    all_runs, loads = [], []
    with tempfile.TemporaryDirectory(prefix="mopp-orbslam3-") as tmp:
        problem = prepare_orbslam3(seq, Path(tmp)) if args.orbslam3 else "not requested (--orbslam3)"
        total = args.runs * len(modes) * (2 if problem is None else 1)
        done, bench_start = 0, time.perf_counter()

        def progress(label: str, stats: dict) -> None:
            nonlocal done
            done += 1
            elapsed = time.perf_counter() - bench_start
            print(
                f"[{done}/{total}] {label}: ATE {stats['ate']:.3f} m, drift {stats['drift']:.2f} %, "
                f"median {stats['median_ms']:.1f} ms, p95 {stats['p95_ms']:.1f} ms; "
                f"load {os.getloadavg()[0]:.1f}; ETA {elapsed / done * (total - done):.0f} s",
                flush=True,
            )

        for _ in range(args.runs):  # interleaved, so both systems see the same machine load
            for name, rate in modes:
                loads.append(os.getloadavg()[0])
                run, stats = one_run(seq, rate, with_backend=not args.no_backend)
                ours[name].append(stats)
                frames[name].append(run.frame_ms)
                all_runs.append(run)
                progress(f"ours {name}", stats)
                if problem is None:
                    peer[name].append(run_orbslam3(seq, Path(tmp), rate))
                    progress(f"ORB-SLAM3 {name}", peer[name][-1])

    rows = [(name, ours[name]) for name, _ in modes]
    pooled = {name: np.concatenate(frames[name]) for name, _ in modes}
    kf_ms, other_ms = keyframe_split(all_runs)
    report = render_report(args, seq, rows, pooled, decode_ms(seq), kf_ms, other_ms, min(loads), max(loads))
    report += "\n".join(orbslam3_lines([(name, peer[name]) for name, _ in modes], problem)) + "\n"
    out = REPO_ROOT / "bench" / "results" / f"slam-{dt.date.today().isoformat()}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report)
    print(report)
    print(f"written {out}")
    return 0


def render_report(args, seq, rows, pooled, png_ms, kf_ms, other_ms, load_min, load_max) -> str:  # noqa: ANN001
    def med(values: list[dict], key: str) -> float:
        return float(np.median([v[key] for v in values]))

    backend = "none (front end only)" if args.no_backend else "BackendProcess (pose graph + loop closing)"
    lines = [
        f"# SLAM front end on KITTI 06 frames 0-50 ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other engineers' jobs "
        f"(1-min load average {load_min:.1f}-{load_max:.1f} at the runs' starts), Python "
        f"{platform.python_version()}, OpenCV {cv2.__version__}, cv2 threads {cv2.getNumThreads()}.",
        f"Command: `{'PYTHONPATH=/tmp/pyorbslam3_pkg ' if args.orbslam3 else ''}"
        f".venv/bin/python -m bench.bench_slam --runs {args.runs}"
        f"{' --no-backend' if args.no_backend else ''}{' --orbslam3' if args.orbslam3 else ''}`",
        f"Clip: {len(seq)} stereo pairs {seq.calibration.width}x{seq.calibration.height}; "
        f"back end: {backend}.",
        "ATE: RMSE after SE(3) Umeyama alignment (no scale). Drift: end-point distance after re-basing both "
        "trajectories on their first pose, % of the ground-truth path length. Times: `SlamSystem.process` "
        "per frame (PNG decoding excluded). Values: median over runs (min-max).",
        "",
        "| feeding | ATE m | drift % | median ms/frame | p95 ms/frame | pooled median / p95 ms | keyframes "
        "| frames not OK | loops |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, values in rows:
        frames = pooled[name]
        lines.append(
            f"| {name} | {span(values, 'ate', '.3f')} | {span(values, 'drift', '.2f')} | "
            f"{span(values, 'median_ms', '.1f')} | {span(values, 'p95_ms', '.1f')} | "
            f"{np.median(frames):.1f} / {np.percentile(frames, 95):.1f} | {med(values, 'keyframes'):.0f} | "
            f"{med(values, 'not_ok'):.0f} | {med(values, 'loops'):.0f} |"
        )
    lines += [
        "",
        f"Keyframe frames (features + stereo + hand-off): median {kf_ms:.1f} ms; other frames (KLT + PnP): "
        f"median {other_ms:.1f} ms. PNG decoding of one stereo pair: {png_ms:.1f} ms (not in the table).",
        "",
        "Peer figures from notes-slam.md (another machine/day): ORB-SLAM3 stereo, 10 Hz: ATE 0.083 m, "
        "drift 1.01 %, 38-55 ms/frame median, p95 ~70 ms.",
    ]
    warnings = {w for _, values in rows for v in values for w in v["backend_warnings"]}
    if warnings:
        lines += ["", "Back-end warnings: " + "; ".join(sorted(warnings))]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
