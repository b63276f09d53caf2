"""Fast starts: SLAM front end on short synthetic drives that are at speed from their first frame.

Sequences (51 frames each, rendered with ``mopp synth`` into ``--cache``, reused when there):

- ``const-K``: KITTI 01's first ~150 m (a highway start) resampled to a constant K m per frame, K = 1, 2, 3;
- ``every-K``: KITTI 01's poses from frame 0, every K-th (``mopp synth --every K``): K m per frame at the
  start, accelerating to 1.3, 4.1 and 7.2 m per frame by the end;
- ``stop-start``: 20 frames at ~2 m per frame, 10 frames standing, then on at ~2 m per frame at once.

``--town-frames N`` (default 51) writes N poses per ``const-K`` drive and renders its first 51 frames: the
synthetic town is laid out around the whole poses file, so N != 51 gives the same drive through another
town (an overfitting check; use another ``--cache``).

Each is run by the front end of every ``--code`` tree (default: this one; pass an old checkout, e.g. a
``git worktree add /tmp/slam-base <commit>``, to compare before and after on the same frames), each in its
own Python process so the two trees never mix. Reported: Sim(3) and SE(3) ATE, end-point drift, distance of
the first 5 frames against the truth, frames not tracked OK, median / p95 ms per frame.

    .venv/bin/python -m bench.bench_slam_fast_start [--code /tmp/slam-base --code .] [--cache DIR]

Writes ``bench/results/slam-fast-start-<date>.md``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from services.slam.evaluation import (
    absolute_trajectory_error,
    endpoint_drift_percent,
    path_length,
    resample_by_distance,
)
from shared.kitti import KittiSequence

REPO_ROOT = Path(__file__).resolve().parents[1]

FRAMES = 51

RUNNER = """
import json, sys, numpy as np
from services.slam.system import run_sequence
from shared.kitti import KittiSequence
seq = KittiSequence.open(sys.argv[1], sys.argv[2])
run = run_sequence(seq, progress=False)
np.save(sys.argv[3], run.poses)
json.dump({"not_ok": [int(i) for i, s in zip(run.frame_indices, run.states) if s.value != "ok"],
           "ms": [float(x) for x in run.frame_ms]}, open(sys.argv[3] + ".json", "w"))
"""


def kitti01() -> np.ndarray:
    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    path = root / "data" / "kitti-gt" / "poses" / "01.txt"
    if not path.is_file():
        sys.exit(f"KITTI 01 poses not found at {path}: set MOPP_SHARED")
    return np.loadtxt(path).reshape(-1, 3, 4)


def poses_files(cache: Path, town_frames: int = FRAMES) -> dict[str, tuple[Path, int]]:
    """name -> (poses file, every) for each sequence; ``town_frames`` poses per constant-speed drive."""
    cache.mkdir(parents=True, exist_ok=True)
    poses = kitti01()[:400]
    files: dict[str, tuple[Path, int]] = {}
    for step in (1, 2, 3):
        path = cache / f"const{step}.txt"
        np.savetxt(path, resample_by_distance(poses, float(step), town_frames).reshape(town_frames, 12))
        files[f"const-{step}"] = (path, 1)
    head = cache / "head01.txt"
    np.savetxt(head, poses[:200].reshape(-1, 12))
    for every in (1, 2, 3):
        files[f"every-{every}"] = (head, every)
    stop = cache / "stopstart.txt"
    order = list(range(0, 40, 2)) + [40] * 10 + list(range(42, 84, 2))
    np.savetxt(stop, poses[order].reshape(-1, 12))
    files["stop-start"] = (stop, 1)
    return files


def render(name: str, poses: Path, every: int, cache: Path) -> Path:
    from mopp.synth import cli as synth_cli

    out = cache / name
    argv = ["--poses", str(poses), "--every", str(every), "--frames", str(FRAMES), "--out", str(out),
            "--sequence", "01", "--workers", "1", "--no-progress"]
    if synth_cli.main(argv) != 0:
        sys.exit(f"mopp synth failed for {name}")
    return out


def run_front_end(code: Path, root: Path) -> tuple[np.ndarray, dict]:
    with tempfile.TemporaryDirectory(prefix="mopp-fast-") as tmp:
        out = Path(tmp) / "poses.npy"
        env = dict(os.environ, PYTHONPATH=str(code))
        subprocess.run([sys.executable, "-c", RUNNER, str(root), "01", str(out)], env=env, check=True,
                       cwd=str(code))
        return np.load(out), json.loads(Path(str(out) + ".json").read_text())


def score(poses: np.ndarray, info: dict, truth: np.ndarray) -> dict:
    return {
        "sim3": absolute_trajectory_error(poses, truth, with_scale=True).rmse,
        "se3": absolute_trajectory_error(poses, truth).rmse,
        "drift": endpoint_drift_percent(poses, truth),
        "first5": path_length(poses[:6]) / path_length(truth[:6]),
        "not_ok": len(info["not_ok"]),
        "median_ms": float(np.median(info["ms"])),
        "p95_ms": float(np.percentile(info["ms"], 95)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", action="append", help="source tree(s) to run (default: this one)")
    parser.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "mopp-fast-start"))
    parser.add_argument("--town-frames", type=int, default=FRAMES,
                        help="poses per constant-speed drive (the town is laid out around all of them)")
    parser.add_argument("--only", help="comma-separated sequence names (default: all)")
    parser.add_argument("--out", help="results file (default bench/results/slam-fast-start-<date>.md)")
    args = parser.parse_args(argv)
    if args.town_frames < FRAMES:
        parser.error(f"--town-frames must be at least {FRAMES}")
    codes = [Path(c).resolve() for c in (args.code or [str(REPO_ROOT)])]
    cache = Path(args.cache)
    rows = []
    only = set(args.only.split(",")) if args.only else None
    for name, (poses, every) in poses_files(cache, args.town_frames).items():
        if only is not None and name not in only:
            continue
        root = render(name, poses, every, cache)
        truth = KittiSequence.open(root, "01").ground_truth
        speeds = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1)
        for code in codes:
            result = score(*run_front_end(code, root), truth)
            rows.append((name, f"{speeds[0]:.1f}-{speeds.max():.1f}", code, result))
            print(name, code, json.dumps({k: round(v, 3) for k, v in result.items()}), flush=True)
    report = render_report(rows, codes, cache, args.town_frames)
    out = Path(args.out) if args.out else \
        REPO_ROOT / "bench" / "results" / f"slam-fast-start-{dt.date.today().isoformat()}.md"
    out.write_text(report)
    print(report)
    print(f"written {out}")
    return 0


def render_report(rows: list, codes: list[Path], cache: Path, town_frames: int = FRAMES) -> str:
    commits = {code: git_commit(code) for code in codes}
    lines = [
        f"# Fast starts: SLAM front end on 51-frame synthetic drives at speed ({dt.date.today().isoformat()})",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} cores shared with other engineers' jobs (1-min load "
        f"{os.getloadavg()[0]:.1f} at the end). Command: `.venv/bin/python -m bench.bench_slam_fast_start "
        + " ".join(f"--code {c}" for c in codes) + f" --cache {cache} --town-frames {town_frames}`",
        "Trees: " + ", ".join(f"`{c}` = {commits[c]}" for c in codes) + ". Front end only (no back end), "
        "frames back to back. ATE in m (Sim(3): with scale; SE(3): without), drift: end-point % of the path, "
        "first 5: distance travelled in frames 0-5 over the truth's.",
        "",
        "| sequence | m/frame | tree | Sim(3) ATE | SE(3) ATE | drift % | first 5 | not OK | median / p95 ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, speed, code, r in rows:
        lines.append(
            f"| {name} | {speed} | {commits[code]} | {r['sim3']:.3f} | {r['se3']:.3f} | {r['drift']:.2f} | "
            f"{r['first5']:.3f} | {r['not_ok']} | {r['median_ms']:.1f} / {r['p95_ms']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def git_commit(code: Path) -> str:
    try:
        head = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(code), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return code.name


if __name__ == "__main__":
    sys.exit(main())
