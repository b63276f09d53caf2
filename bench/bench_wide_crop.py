"""Vehicles found on 16:9 street images: the 480x832 reference against the default input and road-region crops.

Issue 12 asks for "at least as many vehicles as the reference at 480x832 on wide 16:9 street images". The
project holds no 16:9 images, only KITTI frames (about 3.3:1), so a centred 16:9 crop of each frame (667x375 of
1242x375) stands in for one. On such an image the default 256x832 input is height-limited: the frame is shrunk
by 256/375 = 0.68 and two fifths of the input width stay padding, while 480x832 enlarges it by 1.25.

Variants, all the same network (``Detector``, default form, one thread), detections of car/truck/bus with
score >= 0.3, boxes mapped back to the crop:

- ``reference``: the whole crop at 480x832;
- ``default``: the whole crop at the default 256x832;
- ``256x832@T:B``: the band T..B of the crop's height (fractions: sky above T, the nearest road below B
  dropped) at 256x832, with the shipped option ``Detector(rows=(T, B))`` (``--rows T:B``); 0.373:0.92 (rows
  140-345 of 375, 205 rows) gives the reference's scale, 1.25;
- other inputs, e.g. ``288x512``, a 16:9 input for a 16:9 image.

Per variant: vehicles found, how many of the reference's vehicles it finds (IoU >= 0.5), the labelled KITTI
object boxes (Car, Van, Truck inside the crop) found, and the median detect time.

    PYTHONPATH=$PWD .venv/bin/python -m bench.bench_wide_crop --out bench/results/wide-crop-2026-12-15.md

Needs the KITTI images of the data folder (``--data``; default: ``data`` of ``bench_detector.shared_root()``,
``$MOPP_SHARED`` or the folder next to the repository). They are not part of the project.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.bench_kitti_recall import Label, Tally, evaluate, instruction_sets
from bench.bench_kitti_recall import read_labels as read_kitti_labels
from services.detector.band import road_band
from services.detector.box_tracking import iou_matrix
from services.detector.detect import DEFAULT_SIZE, Detection, Detector
from services.detector.options import parse_rows, parse_size
from shared.kitti import KITTI_CAMERA_HEIGHT_M

VEHICLES = ("car", "truck", "bus")
LABELLED = ("Car", "Van", "Truck")
SCORE = 0.3


@dataclass
class Image:
    name: str
    pixels: np.ndarray  # the 16:9 crop
    labels: list[tuple[float, float, float, float]]  # labelled vehicle boxes in crop coordinates
    horizon_row: float = 0.0  # the calibration's principal point row (a crop keeps the rows)
    kitti_labels: list[Label] | None = None  # every label of a KITTI object image, in crop coordinates


def crop_labels(path: Path, x0: int, width: int) -> list[Label]:
    """The KITTI labels of an object image in crop coordinates: boxes clipped to the crop, the share cut off
    added to the truncation (so a label half outside the crop is no longer "moderate"); outside ones dropped."""
    out = []
    for label in read_kitti_labels(path):
        x1, y1, x2, y2 = label.box
        inside = max(0.0, min(x2, x0 + width) - max(x1, x0)) / max(x2 - x1, 1e-9)
        if inside > 0:
            box = (max(x1, x0) - x0, y1, min(x2, x0 + width) - x0, y2)
            out.append(Label(label.cls, box, max(label.truncation, 1.0 - inside), label.occlusion))
    return out


RULE = "rule"  # the band of the band rule (services/detector/band.py), from each image's calibration
CAMERA_HEIGHT = KITTI_CAMERA_HEIGHT_M


def calibration_cy(path: Path, line: str) -> float:
    """Row of the principal point in a KITTI calibration file's projection ``line`` (P0, P2, ...)."""
    for text in path.read_text().splitlines():
        if text.startswith(f"{line}:"):
            return float(text.split()[7])  # row-major 3x4: fx 0 cx tx 0 fy cy ...
    raise SystemExit(f"bench_wide_crop: no {line} in {path}")


def centre_crop_16_9(image: np.ndarray) -> tuple[np.ndarray, int]:
    """The centred 16:9 crop of a wide frame, and its first column."""
    h, w = image.shape[:2]
    width = min(w, int(round(h * 16 / 9)))
    x0 = (w - width) // 2
    return image[:, x0:x0 + width], x0


def read_labels(path: Path, x0: int, width: int) -> list[tuple[float, float, float, float]]:
    """KITTI label_2 vehicle boxes lying at least half inside the crop, shifted to crop coordinates."""
    boxes = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0] not in LABELLED:
            continue
        x1, y1, x2, y2 = (float(v) for v in parts[4:8])
        inside = max(0.0, min(x2, x0 + width) - max(x1, x0)) / max(x2 - x1, 1e-9)
        if inside >= 0.5:
            boxes.append((max(x1, x0) - x0, y1, min(x2, x0 + width) - x0, y2))
    return boxes


def load_images(data: Path) -> list[Image]:
    """KITTI object images (labelled), KITTI 06 colour frames and the grey kitti-mini frames."""
    out = []
    obj = data / "detector" / "kitti_object"
    for path in sorted((obj / "image_2").glob("*.png")):
        crop, x0 = centre_crop_16_9(cv2.imread(str(path), cv2.IMREAD_COLOR))
        label_file = obj / "label_2" / f"{path.stem}.txt"
        out.append(Image(f"object/{path.stem}", crop, read_labels(label_file, x0, crop.shape[1]),
                         calibration_cy(obj / "calib" / f"{path.stem}.txt", "P2"),
                         crop_labels(label_file, x0, crop.shape[1])))
    # the colour frames of odometry 06: its rectified cameras share one principal point row (P0 = P2)
    odometry_06 = calibration_cy(data / "kitti-mini" / "sequences" / "06" / "calib.txt", "P0")
    for path in sorted((data / "detector" / "kitti06_color").glob("*.png")):
        crop = centre_crop_16_9(cv2.imread(str(path), cv2.IMREAD_COLOR))[0]
        out.append(Image(f"06-colour/{path.stem}", crop, [], odometry_06))
    for path in sorted((data / "kitti-mini" / "sequences").glob("*/image_0/*.png")):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        out.append(Image(f"mini/{path.parts[-3]}-{path.stem}", centre_crop_16_9(grey)[0], [],
                         calibration_cy(path.parents[1] / "calib.txt", "P0")))
    return out


def vehicles(detector: Detector, image: np.ndarray) -> list[Detection]:
    """Vehicles in ``image`` (in its band ``detector.rows``, boxes in the whole image's pixels)."""
    return [d for d in detector.detect(image) if d.cls in VEHICLES and d.score >= SCORE]


def matched(found: list, wanted: list, min_iou: float = 0.5) -> int:
    """How many of ``wanted`` boxes are found, one found box each (greedy by IoU)."""
    ious = iou_matrix(np.array(wanted, float).reshape(-1, 4), np.array(found, float).reshape(-1, 4))
    used_w, used_f, n = set(), set(), 0
    for w, f in zip(*np.unravel_index(np.argsort(-ious, axis=None), ious.shape)):
        if ious[w, f] < min_iou:
            break
        if w not in used_w and f not in used_f:
            used_w.add(w), used_f.add(f)
            n += 1
    return n


def parse_variant(text: str) -> tuple[tuple[int, int], tuple[float, float] | str | None]:
    """``HxW`` (the whole crop at that input), ``HxW@TOP:BOTTOM`` (that band of the crop, fractions) or
    ``HxW@rule`` (the band rule's band for each image, from its calibration and KITTI's camera height)."""
    size_text, _, rows_text = text.partition("@")
    try:
        if rows_text == RULE:
            return parse_size(size_text), RULE
        return parse_size(size_text), parse_rows(rows_text) if rows_text else None
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"a variant is HxW or HxW@TOP:BOTTOM, got {text!r}: {exc}") from None


# The band's top row is swept because the count is sensitive to it: a few rows change the scale and the anchor
# grid's alignment, and most of the images are consecutive frames of one drive (the same parked cars).
DEFAULT_VARIANTS = ("256x832", "256x832@rule", "256x832@0.35:0.8", "256x832@0.27:1", "256x832@0.3:1",
                    "320x832@rule", "288x512")


def shifted(rows: tuple[float, float], dy: float) -> tuple[float, float]:
    """The band ``rows`` moved by ``dy`` (a fraction of the image height), kept inside the image."""
    dy = min(max(dy, -rows[0]), 1.0 - rows[1])
    return rows[0] + dy, rows[1] + dy


def phase_sweep(images: list[Image], shifts: list[int]) -> list[str]:
    """The labelled counts of the band rule and of rows 0.35:0.8, each moved by ``shifts`` image rows.

    Why: both bands give the same scale (the image's width fills the input), so what differs between them is
    only where the content lands on the network's stride-8/16/32 anchor grid. A small car near the threshold
    flips with that phase; the sweep shows how large that noise is beside the difference of the two bands.
    """
    labelled = [img for img in images if img.kitti_labels is not None]
    det = Detector(size=DEFAULT_SIZE, score_threshold=0.1, classes=VEHICLES, threads=1)
    lines = ["", f"Band placement sweep on the {len(labelled)} labelled crops (256x832): each band moved by a few "
             "image rows; labelled KITTI boxes found (any size) and moderate recall.", "",
             "| shift (rows of 375) | rule: labelled | rule: moderate | 0.35:0.8: labelled | 0.35:0.8: moderate |",
             "|---|---|---|---|---|"]
    sums = {"rule": [0, 0], "fixed": [0, 0]}
    for shift in shifts:
        cells = []
        for name in ("rule", "fixed"):
            n_labelled, tally = 0, Tally()
            for img in labelled:
                band = road_band(img.pixels.shape[:2], img.horizon_row, CAMERA_HEIGHT, DEFAULT_SIZE) \
                    if name == "rule" else (0.35, 0.8)
                det.rows = shifted(band or (0.0, 1.0), shift / img.pixels.shape[0])
                dets = vehicles(det, img.pixels)
                n_labelled += matched([d.box for d in dets], img.labels)
                evaluate([d for d in dets if d.cls in ("car", "truck")], img.kitti_labels or [], tally)
            found, total = sum(tally.found.values()), sum(tally.labels.values())
            sums[name][0] += n_labelled
            sums[name][1] += found
            cells += [str(n_labelled), f"{found}/{total}"]
        lines.append(f"| {shift:+d} | " + " | ".join(cells) + " |")
    n = len(shifts)
    lines.append(f"| mean | {sums['rule'][0] / n:.1f} | {sums['rule'][1] / n:.1f} | {sums['fixed'][0] / n:.1f} | "
                 f"{sums['fixed'][1] / n:.1f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="folder holding detector/ and kitti-mini/")
    ap.add_argument("--variants", type=parse_variant, nargs="*",
                    default=[parse_variant(v) for v in DEFAULT_VARIANTS],
                    help="compared with the 480x832 reference: HxW or HxW@TOP:BOTTOM (band of the crop's "
                         "height, fractions)")
    ap.add_argument("--out", type=Path, default=None, help="results markdown (default: print only)")
    ap.add_argument("--phase-sweep", default="-16,-8,-4,-2,0,2,4,8,16",
                    help="row shifts of the band rule and of rows 0.35:0.8 on the labelled crops ('' skips it)")
    args = ap.parse_args(argv)
    if args.data is None:
        from bench.bench_detector import shared_root

        args.data = shared_root() / "data"
    images = load_images(args.data)
    if not images:
        print(f"bench_wide_crop: no KITTI images under {args.data}", file=sys.stderr)
        return 2
    def detector(size: tuple[int, int], rows: tuple[float, float] | None = None) -> Detector:
        return Detector(size=size, score_threshold=0.1, classes=VEHICLES, threads=1, rows=rows)

    reference = detector((480, 832))
    variants = [("reference: 480x832, whole crop", reference)]
    rules: dict[str, tuple[int, int]] = {}  # variant name -> its input size, for the band rule's band
    for size, rows in args.variants:
        where = "whole crop" if rows is None else "**the band rule** (horizon + 1.65 m)" if rows == RULE else \
            f"rows {rows[0]:g}:{rows[1]:g} ({rows[0] * 375:.0f}-{rows[1] * 375:.0f} of 375)"
        default = " (the default input)" if size == DEFAULT_SIZE else ""
        name = f"{size[0]}x{size[1]}{default}, {where}"
        variants.append((name, detector(size, None if rows == RULE else rows)))
        if rows == RULE:
            rules[name] = size
    results = {name: {"found": 0, "of_reference": 0, "labelled": 0, "ms": []} for name, _ in variants}
    tallies = {name: Tally() for name, _ in variants}
    n_labels = sum(len(img.labels) for img in images)
    ref_total = 0
    bands: dict[str, list] = {}
    for img in images:
        ref_boxes = None
        for name, det in variants:  # interleaved, so machine load hits every variant alike
            if name in rules:
                det.rows = road_band(img.pixels.shape[:2], img.horizon_row, CAMERA_HEIGHT, rules[name])
                bands.setdefault(name, []).append(det.rows)
            t0 = time.perf_counter()
            dets = vehicles(det, img.pixels)
            results[name]["ms"].append((time.perf_counter() - t0) * 1000)
            boxes = [d.box for d in dets]
            if ref_boxes is None:
                ref_boxes = boxes
                ref_total += len(boxes)
            r = results[name]
            r["found"] += len(boxes)
            r["of_reference"] += matched(boxes, ref_boxes)
            r["labelled"] += matched(boxes, img.labels)
            if img.kitti_labels is not None:
                evaluate([d for d in dets if d.cls in ("car", "truck")], img.kitti_labels, tallies[name])
    h, w = images[0].pixels.shape[:2]
    lines = [
        f"# Vehicles on 16:9 crops of KITTI frames ({dt.date(2026, 12, 22).isoformat()})", "",
        f"Command: `.venv/bin/python -m bench.bench_wide_crop {' '.join(sys.argv[1:] if argv is None else argv)}`; "
        f"{len(images)} images (30 KITTI object, 5 KITTI 06 colour, the rest grey kitti-mini 06 and 01 frames), "
        f"centred 16:9 crops (667x375 of a 1242x375 frame, {w}x{h} of the first one), detector "
        f"{reference.describe().split(';')[0].rsplit(',', 1)[0]} at every size, one thread, {instruction_sets()}, "
        f"car/truck/bus at score >= {SCORE}; load average {os.getloadavg()[0]:.1f} at the end (shared machine: "
        "read the ms as ratios).", "",
        f"| variant | vehicles found | of the reference's {ref_total} (IoU >= 0.5) | labelled KITTI boxes "
        f"({n_labels}, any size) | moderate recall (KITTI object crops) | precision | ms per image, median |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, _ in variants:
        r = results[name]
        t = tallies[name]
        found, total = sum(t.found.values()), sum(t.labels.values())
        lines.append(f"| {name} | {r['found']} | {r['of_reference']} | {r['labelled']} | {found}/{total} | "
                     f"{t.true_pos}/{t.true_pos + t.false_pos} | {statistics.median(r['ms']):.1f} |")
    for name, chosen in bands.items():
        tops, bottoms = [b[0] for b in chosen if b], [b[1] for b in chosen if b]
        lines.append(f"\n{name}: bands {min(tops):.3f}-{max(tops):.3f} : {min(bottoms):.3f}-{max(bottoms):.3f} "
                     f"(top : bottom, fractions, over the {len(chosen)} images; horizons from each calibration)")
    if args.phase_sweep:
        lines += phase_sweep(images, [int(v) for v in args.phase_sweep.split(",")])
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)
        print(f"results written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
