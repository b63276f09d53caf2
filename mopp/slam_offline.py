"""``mopp slam-offline`` (also ``mopp slam --kitti ...``): offline stereo SLAM over a recorded source.

The source is ``--source PATH`` (a KITTI sequence folder, an EuRoC folder or a ROS 2 bag, its kind
detected: shared/sources/detect.py) or ``--kitti ROOT --sequence NN``.

Writes into ``--out``:

- ``trajectory.txt``: KITTI format, one line per frame (camera-to-world 3x4, row-major), after the final
  pose-graph optimisation: each frame re-anchored to its optimised reference keyframe.
- ``keyframes.txt``: ``keyframe_id frame_index`` followed by the 12 numbers of the final keyframe pose.
- ``edges.csv`` (format: :mod:`shared.edgefile`, which ``mopp pareto --edges`` reads): header
  ``kind,a,b,distance``; ``odometry`` edges between consecutive keyframes (distance travelled, metres) and
  ``loop`` edges accepted by the back end.
- with ``--format kitti`` (the default) and/or ``tum``: ``trajectory.<fmt>`` and ``keyframes.<fmt>``, the
  frame and keyframe poses in the files ``evo_ape``/``evo_traj`` read (see services/slam/formats.py).

Exit status: 0 on success, 2 on bad arguments or a missing/truncated dataset, 1 when the back end fails.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mopp.options.slam_offline import build_parser
from services.slam.formats import parse_formats, write_trajectories
from services.slam.system import SlamConfig, SlamRun, run_sequence
from services.slam.tracking import TrackerConfig
from shared.camera import StereoCamera
from shared.edgefile import write_edges_csv
from shared.kitti import DatasetError, write_poses_file
from shared.sources.detect import source_from_args

__all__ = ["build_parser", "main", "write_outputs"]


def write_outputs(run: SlamRun, out_dir: Path, formats: tuple[str, ...] = ("kitti",)) -> None:
    """Write trajectory.txt, keyframes.txt, edges.csv and the evo files (formats in the module docstring)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    time_of_frame = dict(zip(np.asarray(run.frame_indices).tolist(), np.asarray(run.timestamps).tolist()))
    keyframe_poses = np.array([np.asarray(run.keyframe_poses[kf.id])[:3, :4] for kf in run.keyframes])
    keyframe_times = np.array([time_of_frame.get(kf.frame_index, np.nan) for kf in run.keyframes])
    write_trajectories(out_dir, formats, np.asarray(run.timestamps), run.poses, keyframe_times,
                       keyframe_poses.reshape(-1, 3, 4))
    write_poses_file(out_dir / "trajectory.txt", run.poses)
    lines = []
    for kf in run.keyframes:
        pose = np.asarray(run.keyframe_poses[kf.id])[:3, :4].reshape(-1)
        lines.append(f"{kf.id} {kf.frame_index} " + " ".join(f"{v:.9e}" for v in pose))
    (out_dir / "keyframes.txt").write_text("".join(line + "\n" for line in lines))
    write_edges_csv(out_dir / "edges.csv", [(e.kind, e.a, e.b, [e.distance]) for e in run.edges], ["distance"])


def _start_backend(camera: StereoCamera):  # noqa: ANN202 - the back end is optional, typed there
    from services.slam.backend import BackendProcess

    backend = BackendProcess(camera)
    backend.start()
    return backend


def _close_quietly(backend: object | None) -> None:
    try:
        if backend is not None and backend.is_alive():  # type: ignore[attr-defined]
            backend.close(timeout=10.0)  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - already failing; the child also exits with its parent
        pass


def main(argv: list[str] | None = None) -> int:
    """Run ``mopp slam`` with ``argv`` (without the program name); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed the usage error
        return int(exc.code or 0)
    try:
        formats = parse_formats(args.format)
    except ValueError as exc:
        print(f"error: --format: {exc}", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():
        print(f"error: --out {args.out} exists and is not a folder", file=sys.stderr)
        return 2
    try:
        seq = source_from_args(args, "mopp slam-offline")
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    backend = None
    if not args.no_loop_closing:
        try:
            backend = _start_backend(seq.calibration)
        except Exception as exc:  # noqa: BLE001 - reported, the user may rerun with --no-loop-closing
            print(
                f"error: the SLAM back end did not start ({type(exc).__name__}: {exc}); "
                "rerun with --no-loop-closing to run the front end only",
                file=sys.stderr,
            )
            return 1
    try:
        run = run_sequence(seq, backend=backend, progress=not args.no_progress, timeout=args.backend_timeout,
                           config=SlamConfig(tracker=TrackerConfig.preset(args.tracker)))
    except DatasetError as exc:  # an image unreadable in the middle of the run (truncated PNG)
        _close_quietly(backend)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_outputs(run, args.out, formats)

    lost = sum(state.value != "ok" for state in run.states)
    for index, warning in run.warnings:
        if index < 0:
            print(f"warning: {warning}", file=sys.stderr)
    print(
        f"{len(run.poses)} frames, {len(run.keyframes)} keyframes, "
        f"{sum(e.kind == 'loop' for e in run.edges)} loops, {lost} frames not tracked OK, "
        f"front end median {np.median(run.frame_ms):.1f} ms/frame -> {args.out}",
        file=sys.stderr,
    )
    return 1 if any(index < 0 for index, _ in run.warnings) else 0


if __name__ == "__main__":
    sys.exit(main())
