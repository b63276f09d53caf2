"""Local bundle adjustment: cost per keyframe and accuracy against the front end, on the same keyframes.

The front end runs once over each sequence; its keyframes (with the KLT observations it hands over) are
then fed, in order, to :class:`~services.slam.local_mapping.LocalMapper` in this process, timing each
insertion (association + gtsam solve + outlier detachment). Accuracy: keyframe positions chained from the
relative poses the pose graph would get (front end: ``inv(pose[prev]) @ pose``; local BA: the refined
relative pose at insertion), ATE after SE(3) alignment and end-point drift against the truth.

    .venv/bin/python -m bench.bench_local_ba [--sequence ROOT:NN[:START:END]] ...

Default sequences: kitti-mini 06 (real KITTI, from the shared data folder, $MOPP_SHARED) and, when
present, the synthetic KITTI 07 route's first 400 frames under /work/data/synth07.
Writes ``bench/results/local-ba-<date>.md``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import sys
from pathlib import Path

import numpy as np

from services.slam.evaluation import absolute_trajectory_error, endpoint_drift_percent
from services.slam.local_mapping import LocalMapper, LocalMappingConfig
from services.slam.system import run_sequence
from shared.kitti import KittiSequence

REPO_ROOT = Path(__file__).resolve().parents[1]


def default_sequences() -> list[str]:
    shared = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    out = [f"{shared / 'data' / 'kitti-mini'}:06"]
    if Path("/work/data/synth07/sequences/07").is_dir():
        out.append("/work/data/synth07:07:0:400")
    return out


def open_sequence(spec: str) -> KittiSequence:
    parts = spec.split(":")
    start, end = (int(parts[2]), int(parts[3])) if len(parts) == 4 else (None, None)
    return KittiSequence.open(parts[0], parts[1], start, end)


def chain(first: np.ndarray, relatives: list[np.ndarray]) -> np.ndarray:
    poses = [first]
    for relative in relatives:
        poses.append(poses[-1] @ relative)
    return np.array(poses)


def measure(spec: str, config: LocalMappingConfig) -> dict:
    seq = open_sequence(spec)
    run = run_sequence(seq, progress=False)
    camera = seq.calibration
    mapper = LocalMapper(camera.fx, camera.fy, camera.cx, camera.cy, camera.baseline, config)
    keyframes = run.keyframes
    position = {int(f): i for i, f in enumerate(seq.frame_indices)}
    truth = np.array([seq.ground_truth[position[kf.frame_index]] for kf in keyframes])
    front, refined, results = [], [], []
    for prev, kf in zip([None, *keyframes[:-1]], keyframes):
        relative = None if prev is None or kf.prev_id != prev.id else np.linalg.inv(prev.pose) @ kf.pose
        results.append(mapper.insert(kf, relative))
        if prev is not None:
            front.append(np.linalg.inv(prev.pose) @ kf.pose)
            refined.append(mapper.relative(prev.id, kf.id) if relative is not None else front[-1])
    ours, frontend = chain(keyframes[0].pose, refined), chain(keyframes[0].pose, front)
    ms = np.array([r.ms for r in results[1:]])
    return {
        "spec": spec, "keyframes": len(keyframes),
        "front_ate": absolute_trajectory_error(frontend, truth).rmse,
        "front_drift": endpoint_drift_percent(frontend, truth),
        "ba_ate": absolute_trajectory_error(ours, truth).rmse,
        "ba_drift": endpoint_drift_percent(ours, truth),
        "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
        "landmarks": float(np.median([r.landmarks for r in results[1:]])),
        "observations": float(np.median([r.observations for r in results[1:]])),
        "outliers": float(np.median([r.outliers for r in results[1:]])),
        "load": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", action="append", help="ROOT:NN or ROOT:NN:START:END")
    args = parser.parse_args(argv)
    config = LocalMappingConfig()
    rows = []
    for spec in args.sequence or default_sequences():
        rows.append(measure(spec, config))
        print(rows[-1], flush=True)
    lines = [
        f"# Local bundle adjustment: cost per keyframe and accuracy ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other engineers' jobs. Command: "
        f"`.venv/bin/python -m bench.bench_local_ba"
        + "".join(f" --sequence {spec}" for spec in (args.sequence or [])) + "`",
        f"Settings: window {config.window} keyframes ({config.fixed} held fixed), {config.iterations} "
        f"Levenberg-Marquardt iterations, stereo factors (GenericStereoFactor3D, {config.pixel_sigma} px) on "
        f"each keyframe's own points + mono factors on the KLT observations in the next keyframe, Huber "
        f"kernels, landmarks seen by >= {config.min_observations} window keyframes. Time: one "
        "`LocalMapper.insert` (association + solve + outlier detachment), single process.",
        "Accuracy: keyframe trajectory chained from the relative poses handed to the pose graph, ATE after "
        "SE(3) alignment (m) and end-point drift (%).",
        "",
        "| sequence | keyframes | front end ATE / drift | local BA ATE / drift | ms per keyframe median / p95 "
        "| landmarks | observations | outliers | load |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['spec']} | {r['keyframes']} | {r['front_ate']:.3f} / {r['front_drift']:.2f} | "
            f"{r['ba_ate']:.3f} / {r['ba_drift']:.2f} | {r['median_ms']:.0f} / {r['p95_ms']:.0f} | "
            f"{r['landmarks']:.0f} | {r['observations']:.0f} | {r['outliers']:.0f} | {r['load']:.1f} |"
        )
    report = "\n".join(lines) + "\n"
    out = REPO_ROOT / "bench" / "results" / f"local-ba-{dt.date.today().isoformat()}.md"
    out.write_text(report)
    print(report)
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
