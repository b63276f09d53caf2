"""Detector benchmark: speed per KITTI frame and vehicles found, for several input sizes and backends.

Run from the repository root:  ``.venv/bin/python -m bench.bench_detector [--repeats 20] [--sizes ...]``

Measures, on a KITTI-shaped colour frame (1242x375), the full ``Detector.detect`` call (letterbox, network,
decoding, NMS): median and p95 wall time and median CPU time of the process (CPU time shows how much of a
wall-time spread comes from other jobs on a shared machine), for torch eager and onnxruntime with 1 and 2
threads at the default size, and 1 thread at the other sizes. Then recall of the labelled KITTI Car/Truck
boxes (IoU >= 0.5, any of car/truck/bus) and the number of car/truck detections on the kitti06_color frames
(colour and grey). Writes ``bench/results/detector-<date>.md`` and prints it. Needs ../shared (or
$MOPP_SHARED) for the images.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from services.detector.detect import DEFAULT_SIZE, Detector, box_iou

REPO_ROOT = Path(__file__).resolve().parents[1]

COUNTED = ("car", "truck")
MATCHABLE = ("car", "truck", "bus")  # the COCO model calls some KITTI trucks buses


def shared_root() -> Path:
    root = Path(os.environ.get("MOPP_SHARED", REPO_ROOT.parent / "shared"))
    if not (root / "data" / "detector").is_dir():
        raise SystemExit(f"bench_detector: {root}/data/detector is absent (set MOPP_SHARED)")
    return root


def parse_size(text: str) -> tuple[int, int]:
    h, w = (int(v) for v in text.lower().split("x"))
    return h, w


def time_detector(detector: Detector, image: np.ndarray, repeats: int, bar: tqdm) -> dict[str, float]:
    for _ in range(3):  # warm-up: oneDNN primitive creation, allocator
        detector.detect(image)
    wall, cpu = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        detector.detect(image)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        bar.update(1)
    return {
        "median": 1e3 * float(np.median(wall)),
        "p95": 1e3 * float(np.percentile(wall, 95)),
        "cpu": 1e3 * float(np.median(cpu)),
    }


def labelled_recall(detector: Detector, root: Path) -> tuple[int, int, list[str]]:
    """(found, labelled, misses) over KITTI object Car/Truck labels, IoU >= 0.5 with any matchable class."""
    found, total, misses = 0, 0, []
    for label_path in sorted((root / "label_2").glob("*.txt")):
        image = cv2.imread(str(root / "image_2" / f"{label_path.stem}.png"))
        dets = detector.detect(image)
        boxes = np.array([d.box for d in dets]).reshape(-1, 4)
        for line in label_path.read_text().splitlines():
            fields = line.split()
            if not fields or fields[0] not in ("Car", "Truck"):
                continue
            total += 1
            gt = np.array([float(v) for v in fields[4:8]])
            ious = box_iou(gt, boxes) if len(boxes) else np.zeros(0)
            if len(ious) and ious.max() >= 0.5:
                found += 1
            else:
                misses.append(f"{label_path.stem} {fields[0]} ({gt[2] - gt[0]:.0f} px wide)")
    return found, total, misses


def odometry_counts(detector: Detector, root: Path) -> tuple[int, int]:
    """Car/truck detections summed over the kitti06_color frames, (colour, grey)."""
    colour = grey = 0
    for path in sorted(root.glob("*.png")):
        image = cv2.imread(str(path))
        colour += sum(d.cls in COUNTED for d in detector.detect(image))
        grey += sum(d.cls in COUNTED for d in detector.detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)))
    return colour, grey


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per configuration")
    parser.add_argument("--sizes", nargs="+", type=parse_size,
                        default=[(416, 416), DEFAULT_SIZE, (288, 928), (320, 1024), (384, 1248)])
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    data = shared_root() / "data" / "detector"
    frame = cv2.imread(str(data / "kitti_object" / "image_2" / "000001.png"))

    configs = [(size, backend, 1) for size in args.sizes for backend in ("torch", "onnxruntime")]
    configs += [(DEFAULT_SIZE, backend, 2) for backend in ("torch", "onnxruntime")]
    rows = []
    with tqdm(total=len(configs) * args.repeats, unit="frame", desc="timing") as bar:
        for size, backend, threads in configs:
            bar.set_postfix_str(f"{size[0]}x{size[1]} {backend} {threads}t")
            detector = Detector(size=size, threads=threads, backend=backend, classes=MATCHABLE)
            timing = time_detector(detector, frame, args.repeats, bar)
            quality = None
            if threads == 1 and backend == "torch":
                quality = (labelled_recall(detector, data / "kitti_object"),
                           odometry_counts(detector, data / "kitti06_color"))
            rows.append((size, backend, threads, timing, quality))
    torch.set_num_threads(1)

    today = datetime.date.today().isoformat()
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [
        f"# Detector benchmark, {today}",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load} at the end (shared with "
        "other jobs: wall time spreads with the load; CPU time is the process's, all threads). "
        f"torch {torch.__version__}. Frame: KITTI object 000001 (1242x375, colour), full `Detector.detect` "
        f"call, {args.repeats} timed calls after 3 warm-up calls. Default size: "
        f"{DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}.",
        "",
        "Recall: labelled KITTI object Car/Truck boxes found with IoU >= 0.5 (classes car/truck/bus, "
        "score >= 0.3). kitti06: car/truck detections summed over the 5 kitti06_color frames (no labels), "
        "colour / grey.",
        "",
        "| input HxW | backend | threads | median ms | p95 ms | CPU ms (median) | recall "
        "| kitti06 colour / grey |",
        "|---|---|---|---|---|---|---|---|",
    ]
    misses_by_size = {}
    for size, backend, threads, t, quality in rows:
        recall = kitti06 = ""
        if quality:
            (found, total, misses), (colour, grey) = quality
            recall, kitti06 = f"{found}/{total}", f"{colour} / {grey}"
            misses_by_size[size] = misses
        lines.append(f"| {size[0]}x{size[1]} | {backend} | {threads} | {t['median']:.1f} | {t['p95']:.1f} | "
                     f"{t['cpu']:.1f} | {recall} | {kitti06} |")
    lines += ["", "Missed labelled vehicles per size:", ""]
    lines += [f"- {h}x{w}: {', '.join(m) or 'none'}" for (h, w), m in misses_by_size.items()]
    lines += ["", f"Reproduce: `.venv/bin/python -m bench.bench_detector --repeats {args.repeats}`", ""]
    report = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    target = args.out / f"detector-{today}.md"
    target.write_text(report)
    print(report)
    print(f"written to {target}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
