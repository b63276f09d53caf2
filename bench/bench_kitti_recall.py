"""Recall and precision of the detector on the 30 labelled KITTI object images, per class, at IoU 0.5, with the ms.

Images: KITTI object training frames 000000-000029 (``image_2``, ``label_2``; 64 Car, 5 Van, 5 Truck, 2 Tram
labels), found in ``$MOPP_SHARED/data/detector/kitti_object`` (not part of the project: CC BY-NC-SA).

Evaluation (as KITTI's 2-D benchmark at its "moderate" level, class-agnostic among vehicles):

- **Counted labels**: Car, Van, Truck, Tram boxes at least 25 px tall, occlusion <= 1 (fully visible or partly
  occluded), truncation <= 0.3. The other vehicle labels (smaller, more occluded or truncated) are *ignored*:
  finding them is neither a hit nor a false positive, missing them is no miss. The "all labels" columns count
  every vehicle label instead, however small or hidden.
- **Class mapping COCO -> KITTI**: the detector runs as the service does (classes car and truck, score >= 0.3,
  class-agnostic NMS). A detection of either class matches any vehicle label (Car, Van, Truck, Tram): a van is a
  COCO car or truck, a tram has no COCO class of its own (bus/train are not asked for). Recall is reported per
  KITTI class of the label; "right class" counts Car labels found as car and Truck labels found as truck.
- **Matching**: detections in descending score, each to the unmatched label of highest IoU >= 0.5.
- **Precision**: unmatched detections are false positives unless they match an ignored vehicle label, a
  Pedestrian/Cyclist/Misc/Person_sitting label (IoU >= 0.5), or lie at least half inside a DontCare region.

Variants: every form of ``Detector(optimise=...)`` probed at start (eager, channels-first, onednn,
onnxruntime exported from torch; bf16 only where the CPU has it) at each size, ``auto`` (the default, what the
probe picks), and the shipped ONNX file in onnxruntime (``backend="onnxruntime"``) at 480x832 and 640x1120
(the references of issue 21) and 256x832. One thread each; ms = median of the full ``detect`` call over every
image and ``--passes`` passes, variants interleaved image by image.

    PYTHONPATH=$PWD .venv/bin/python -m bench.bench_kitti_recall --out bench/results/kitti-recall-2026-12-22.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from services.detector.box_tracking import iou_matrix
from services.detector.detect import Detection, Detector
from services.detector.probe import candidate_forms, cpu_identity

VEHICLES = ("Car", "Van", "Truck", "Tram")
OTHER_OBJECTS = ("Pedestrian", "Cyclist", "Misc", "Person_sitting")
MIN_HEIGHT, MAX_OCCLUSION, MAX_TRUNCATION = 25.0, 1, 0.3  # KITTI's "moderate"
IOU = 0.5
SIZES = ((256, 832), (288, 928), (320, 1024), (384, 1248))
REFERENCE_SIZES = ((256, 832), (480, 832), (640, 1120))


@dataclass
class Label:
    cls: str
    box: tuple[float, float, float, float]
    truncation: float
    occlusion: int

    @property
    def counted(self) -> bool:
        return (self.cls in VEHICLES and self.box[3] - self.box[1] >= MIN_HEIGHT
                and self.occlusion <= MAX_OCCLUSION and self.truncation <= MAX_TRUNCATION)


@dataclass
class Tally:
    found: dict = field(default_factory=lambda: defaultdict(int))
    labels: dict = field(default_factory=lambda: defaultdict(int))
    found_all: dict = field(default_factory=lambda: defaultdict(int))
    labels_all: dict = field(default_factory=lambda: defaultdict(int))
    right_class: int = 0
    right_class_of: int = 0
    true_pos: int = 0
    false_pos: int = 0


def read_labels(path: Path) -> list[Label]:
    labels = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts:
            labels.append(Label(parts[0], tuple(float(v) for v in parts[4:8]), float(parts[1]), int(parts[2])))
    return labels


def inside_share(box, region) -> float:
    ix = max(0.0, min(box[2], region[2]) - max(box[0], region[0]))
    iy = max(0.0, min(box[3], region[3]) - max(box[1], region[1]))
    return ix * iy / max((box[2] - box[0]) * (box[3] - box[1]), 1e-9)


def evaluate(detections: list[Detection], labels: list[Label], tally: Tally) -> None:
    """Add one image's hits, misses and false positives to ``tally`` (rules in the module docstring)."""
    vehicles = [label for label in labels if label.cls in VEHICLES]
    detections = sorted(detections, key=lambda d: -d.score)
    boxes = np.array([d.box for d in detections]).reshape(-1, 4)
    for subset, found, total in ((vehicles, tally.found_all, tally.labels_all),
                                 ([v for v in vehicles if v.counted], tally.found, tally.labels)):
        matched = match(boxes, subset)
        for i, label in enumerate(subset):
            total[label.cls] += 1
            found[label.cls] += i in matched.values()
    counted = [v for v in vehicles if v.counted]
    matched = match(boxes, counted)
    for d, label in ((detections[j], counted[i]) for j, i in matched.items()):
        if label.cls in ("Car", "Truck"):
            tally.right_class_of += 1
            tally.right_class += d.cls == label.cls.lower()
    ignored = [label.box for label in labels if label.cls in OTHER_OBJECTS or (label.cls in VEHICLES
                                                                              and not label.counted)]
    dont_care = [label.box for label in labels if label.cls == "DontCare"]
    for j, d in enumerate(detections):
        if j in matched:
            tally.true_pos += 1
        elif not any(iou_matrix(np.array([d.box]), np.array([box]))[0, 0] >= IOU for box in ignored) and \
                not any(inside_share(d.box, region) >= 0.5 for region in dont_care):
            tally.false_pos += 1


def match(boxes: np.ndarray, labels: list[Label]) -> dict[int, int]:
    """Detection index -> label index: greedy by score (boxes come sorted), best IoU >= 0.5, one each."""
    if not len(boxes) or not labels:
        return {}
    iou = iou_matrix(boxes, np.array([label.box for label in labels]))
    taken: dict[int, int] = {}
    for j in range(len(boxes)):
        free = [i for i in range(len(labels)) if i not in taken.values() and iou[j, i] >= IOU]
        if free:
            taken[j] = max(free, key=lambda i: iou[j, i])
    return taken


def variants(forms: list[str]) -> dict[str, Detector]:
    built = {}
    for size in SIZES:
        text = f"{size[0]}x{size[1]}"
        for form in forms:
            built[f"{text} torch {form}"] = Detector(size=size, threads=1, optimise=form)
        if size == SIZES[0]:
            built[f"{text} auto (default)"] = Detector(size=size, threads=1)
    for size in REFERENCE_SIZES:
        built[f"{size[0]}x{size[1]} onnxruntime, shipped file"] = Detector(size=size, threads=1,
                                                                         backend="onnxruntime")
    return built


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path(os.environ.get("MOPP_SHARED", "../shared")) / "data" /
                        "detector" / "kitti_object")
    parser.add_argument("--passes", type=int, default=3, help="timing passes over the images (default 3)")
    parser.add_argument("--out", type=Path, help="write the markdown table here too")
    args = parser.parse_args(argv)
    names = sorted((args.data / "image_2").glob("*.png"))
    if not names:
        raise SystemExit(f"bench_kitti_recall: no images in {args.data / 'image_2'} (set MOPP_SHARED or --data)")
    images = [cv2.imread(str(p)) for p in names]
    labels = [read_labels(args.data / "label_2" / f"{p.stem}.txt") for p in names]
    torch.set_num_threads(1)
    detectors = variants(candidate_forms(torch.device("cpu")))
    load_before = os.getloadavg()
    times: dict[str, list[float]] = defaultdict(list)
    tallies = {name: Tally() for name in detectors}
    for rep in range(args.passes):
        for image, image_labels in zip(images, labels):
            for name, detector in detectors.items():
                start = time.perf_counter()
                found = detector.detect(image)
                times[name].append((time.perf_counter() - start) * 1e3)
                if rep == 0:
                    evaluate(found, image_labels, tallies[name])
    lines = report(detectors, tallies, times, len(names), load_before, os.getloadavg(), args.passes)
    print("\n".join(lines))
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


def instruction_sets() -> str:
    """What the CPU offers the network: torch's kernel level, and whether AVX-512 / AMX are there."""
    flags = set()
    try:
        flags = {f for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")
                 for f in line.split(":", 1)[1].split()}
    except OSError:
        pass
    avx512 = "AVX-512" if any(f.startswith("avx512") for f in flags) else "no AVX-512"
    amx = "AMX" if any(f.startswith("amx") for f in flags) else "no AMX"
    return f"{torch.backends.cpu.get_cpu_capability()} kernels, {avx512}, {amx}"


def report(detectors, tallies, times, n_images, load_before, load_after, passes) -> list[str]:
    model, _ = cpu_identity()
    auto = detectors[f"{SIZES[0][0]}x{SIZES[0][1]} auto (default)"]
    lines = [f"# Detector recall/precision on {n_images} labelled KITTI images, {dt.date(2026, 12, 22)}", "",
             f"Machine: {model}, {os.cpu_count()} cores, **{instruction_sets()}**; Python "
             f"{platform.python_version()}, torch {torch.__version__}; one thread; load average "
             f"{load_before[0]:.1f} before, {load_after[0]:.1f} "
             f"after. ms: median of the full detect call over {n_images} images x {passes} passes, interleaved.",
             f"The default (auto) chose: {auto.describe()}.", "",
             "Counted labels (KITTI moderate: >= 25 px tall, occlusion <= 1, truncation <= 0.3); IoU >= 0.5, "
             "class-agnostic among vehicles; `python -m bench.bench_kitti_recall`.", "",
             "| input | variant | ms | Car | Van | Truck | Tram | recall | precision | right class | "
             "all labels (any size/occlusion) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in detectors:
        t = tallies[name]
        size, _, variant = name.partition(" ")
        per_class = [f"{t.found[c]}/{t.labels[c]}" for c in VEHICLES]
        found, total = sum(t.found.values()), sum(t.labels.values())
        found_all, total_all = sum(t.found_all.values()), sum(t.labels_all.values())
        precision = t.true_pos / max(t.true_pos + t.false_pos, 1)
        lines.append(f"| {size} | {variant} | {statistics.median(times[name]):.1f} | " + " | ".join(per_class) +
                     f" | {found}/{total} ({100 * found / max(total, 1):.0f} %) | "
                     f"{t.true_pos}/{t.true_pos + t.false_pos} ({100 * precision:.0f} %) | "
                     f"{t.right_class}/{t.right_class_of} | {found_all}/{total_all} |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
