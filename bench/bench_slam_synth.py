"""SLAM on the synthetic town: loops found and whether they are true, ATE before and after optimisation.

Renders (or reuses) a synthetic sequence with ground truth, runs the SLAM front end with the back
end in its own process (as the service does), and reports: keyframes, loops accepted and the
ground-truth distance between each loop's two keyframes (a loop is *true* when the two camera
centres are within ``--true-radius`` metres), ATE (SE(3)-aligned) of the tracked trajectory and of
the optimised one, and end-point drift. Writes bench/results/slam-synth-<date>.md.

    .venv/bin/python -m bench.bench_slam_synth [--route default|short] [--seed 7] [--rate 0]
"""

from __future__ import annotations

import argparse
import datetime
import os
import tempfile
from pathlib import Path

import numpy as np

from mopp.synth import cli as synth_cli
from services.slam.backend import BackendProcess
from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent
from services.slam.system import run_sequence
from shared.kitti import KittiSequence

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--route", default=None, help="synth route preset (if the generator has presets)")
    parser.add_argument("--rate", type=float, default=0.0, help="pace frames at this many Hz (0: back to back)")
    parser.add_argument("--true-radius", type=float, default=3.0)
    default_cache = os.environ.get("MOPP_CACHE", str(Path(tempfile.gettempdir()) / "mopp-bench"))
    parser.add_argument("--cache", default=default_cache)
    args = parser.parse_args(argv)

    root = Path(args.cache) / f"synth-seed{args.seed}{'-' + args.route if args.route else ''}"
    synth_argv = ["--out", str(root), "--seed", str(args.seed), "--no-progress"]
    if args.route:
        synth_argv += ["--route", args.route]
    if synth_cli.main(synth_argv) != 0:
        return 2
    seq = KittiSequence.open(root, "00")
    backend = BackendProcess(seq.calibration)
    backend.start()
    run = run_sequence(seq, backend=backend, progress=True, rate_hz=args.rate or None)

    truth = seq.ground_truth
    frame_pos = {int(f): i for i, f in enumerate(seq.frame_indices)}
    kf_frame = {kf.id: kf.frame_index for kf in run.keyframes}
    loops = [e for e in run.events if hasattr(e, "T_a_b")]
    rows = []
    for loop in loops:
        ca = truth[frame_pos[kf_frame[int(loop.a)]]][:3, 3]
        cb = truth[frame_pos[kf_frame[int(loop.b)]]][:3, 3]
        rows.append((int(loop.a), int(loop.b), int(loop.inliers), float(np.linalg.norm(ca - cb))))
    true_loops = sum(d <= args.true_radius for *_, d in rows)
    before = absolute_trajectory_error(run.tracked_poses, truth)
    after = absolute_trajectory_error(run.poses, truth)
    ms = run.frame_ms
    feeding = f"paced at {args.rate:.0f} Hz" if args.rate else "back to back"
    lines = [
        f"# SLAM on the synthetic town ({datetime.date.today()})",
        "",
        f"Sequence: {root} ({len(seq)} frames), back end in its own process, frames "
        f"{feeding}. Machine: 2 shared cores.",
        "",
        "| keyframes | loops accepted | true loops | ATE tracked (m) | ATE optimised (m) | drift tracked % | "
        "drift optimised % | median ms/frame | p95 ms/frame |",
        "|---|---|---|---|---|---|---|---|---|",
        f"| {len(run.keyframes)} | {len(loops)} | {true_loops} | {before.rmse:.3f} | {after.rmse:.3f} | "
        f"{endpoint_drift_percent(run.tracked_poses, truth):.2f} | {endpoint_drift_percent(run.poses, truth):.2f} | "
        f"{np.median(ms):.1f} | {np.percentile(ms, 95):.1f} |",
        "",
        "| loop a | loop b | inliers | ground-truth distance (m) |",
        "|---|---|---|---|",
        *[f"| {a} | {b} | {n} | {d:.2f} |" for a, b, n, d in rows],
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    out = REPO / "bench" / "results" / f"slam-synth-{datetime.date.today()}.md"
    out.write_text(text)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
