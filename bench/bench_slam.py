"""Benchmark of the SLAM front end on the KITTI 06 clip (kitti-mini, frames 0-50): accuracy and speed.

For each feeding mode — back to back (as fast as the front end goes) and paced at the camera's 10 Hz — the
clip runs ``--runs`` times through :class:`~services.slam.system.SlamSystem` with the back end
(:class:`~services.slam.backend.BackendProcess`, pose graph + loop closing in its own process) running.
Measured per run: ATE (RMSE after SE(3) Umeyama alignment), end-point drift (% of the ground-truth path),
the front end's ms per frame (``SlamSystem.process``: tracking, keyframe decision and, on keyframes,
features + stereo + hand-off; PNG decoding excluded and reported apart), keyframes, frames not tracked OK.
Reported: medians over runs of each run's median / p95 ms, and all frames pooled.

Usage: ``.venv/bin/python bench/bench_slam.py [--runs 3] [--no-backend]``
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

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from services.slam.camera import StereoCamera  # noqa: E402
from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent  # noqa: E402
from services.slam.system import SlamRun, run_sequence  # noqa: E402
from shared.kitti import KittiSequence  # noqa: E402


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

        backend = BackendProcess(StereoCamera.from_calibration(seq.calibration))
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per feeding mode")
    parser.add_argument("--no-backend", action="store_true", help="front end only")
    args = parser.parse_args(argv)

    seq = KittiSequence.open(kitti_mini(), "06")
    load_before = os.getloadavg()
    modes = [("back to back", None), ("paced 10 Hz", 10.0)]
    rows, pooled, all_runs = [], {}, []
    total = len(modes) * args.runs
    done = 0
    bench_start = time.perf_counter()
    for name, rate in modes:
        stats_list, frames = [], []
        for _ in range(args.runs):
            run, stats = one_run(seq, rate, with_backend=not args.no_backend)
            stats_list.append(stats)
            frames.append(run.frame_ms)
            all_runs.append(run)
            done += 1
            elapsed = time.perf_counter() - bench_start
            print(
                f"[{done}/{total}] {name}: ATE {stats['ate']:.3f} m, drift {stats['drift']:.2f} %, "
                f"median {stats['median_ms']:.1f} ms, p95 {stats['p95_ms']:.1f} ms, "
                f"{len(seq) / stats['wall_s']:.1f} frames/s; ETA {elapsed / done * (total - done):.0f} s",
                flush=True,
            )
        rows.append((name, stats_list))
        pooled[name] = np.concatenate(frames)

    kf_ms, other_ms = keyframe_split(all_runs)
    load_after = os.getloadavg()
    report = render_report(args, seq, rows, pooled, decode_ms(seq), kf_ms, other_ms, load_before, load_after)
    out = REPO_ROOT / "bench" / "results" / f"slam-{dt.date.today().isoformat()}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(report)
    print(report)
    print(f"written {out}")
    return 0


def render_report(args, seq, rows, pooled, png_ms, kf_ms, other_ms, load_before, load_after) -> str:  # noqa: ANN001
    def med(values: list[dict], key: str) -> float:
        return float(np.median([v[key] for v in values]))

    def span(values: list[dict], key: str, fmt: str) -> str:
        vals = [v[key] for v in values]
        return f"{np.median(vals):{fmt}} ({min(vals):{fmt}}-{max(vals):{fmt}})"

    backend = "none (front end only)" if args.no_backend else "BackendProcess (pose graph + loop closing)"
    lines = [
        f"# SLAM front end on KITTI 06 frames 0-50 ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other engineers' jobs "
        f"(load average {load_before[0]:.2f} before, {load_after[0]:.2f} after), Python "
        f"{platform.python_version()}, OpenCV {cv2.__version__}, cv2 threads {cv2.getNumThreads()}.",
        f"Command: `.venv/bin/python bench/bench_slam.py --runs {args.runs}"
        f"{' --no-backend' if args.no_backend else ''}`",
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
        "Peer on the same clip (notes-slam.md, not re-run here): ORB-SLAM3 stereo (pyorbslam3, 2000 ORB, "
        "self-trained 1000-word vocabulary), 10 Hz: ATE 0.083 m, drift 1.01 %, 38-55 ms/frame median, "
        "p95 ~70 ms.",
    ]
    warnings = {w for _, values in rows for v in values for w in v["backend_warnings"]}
    if warnings:
        lines += ["", "Back-end warnings: " + "; ".join(sorted(warnings))]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
