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

from services.detector.box_tracking import iou_matrix
from services.detector.detect import DEFAULT_SIZE, Detection, Detector
from services.detector.options import parse_rows, parse_size

VEHICLES = ("car", "truck", "bus")
LABELLED = ("Car", "Van", "Truck")
SCORE = 0.3


@dataclass
class Image:
    name: str
    pixels: np.ndarray  # the 16:9 crop
    labels: list[tuple[float, float, float, float]]  # labelled vehicle boxes in crop coordinates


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
        out.append(Image(f"object/{path.stem}", crop, read_labels(obj / "label_2" / f"{path.stem}.txt", x0,
                                                                crop.shape[1])))
    for path in sorted((data / "detector" / "kitti06_color").glob("*.png")):
        out.append(Image(f"06-colour/{path.stem}", centre_crop_16_9(cv2.imread(str(path), cv2.IMREAD_COLOR))[0], []))
    for path in sorted((data / "kitti-mini" / "sequences").glob("*/image_0/*.png")):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        out.append(Image(f"mini/{path.stem}", centre_crop_16_9(grey)[0], []))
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


def parse_variant(text: str) -> tuple[tuple[int, int], tuple[float, float] | None]:
    """``HxW`` (the whole crop at that input) or ``HxW@TOP:BOTTOM`` (that band of the crop, fractions)."""
    size_text, _, rows_text = text.partition("@")
    try:
        return parse_size(size_text), parse_rows(rows_text) if rows_text else None
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"a variant is HxW or HxW@TOP:BOTTOM, got {text!r}: {exc}") from None


# The band's top row is swept because the count is sensitive to it: a few rows change the scale and the anchor
# grid's alignment, and most of the images are consecutive frames of one drive (the same parked cars).
DEFAULT_VARIANTS = ("256x832", *(f"256x832@{top}:1" for top in ("0.2", "0.22", "0.24", "0.26", "0.27", "0.28", "0.3",
                                                                 "0.32")),
                    "256x832@0.373:0.92", *(f"320x832@{top}:1" for top in ("0.2", "0.25", "0.27", "0.3")), "288x512")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="folder holding detector/ and kitti-mini/")
    ap.add_argument("--variants", type=parse_variant, nargs="*",
                    default=[parse_variant(v) for v in DEFAULT_VARIANTS],
                    help="compared with the 480x832 reference: HxW or HxW@TOP:BOTTOM (band of the crop's "
                         "height, fractions)")
    ap.add_argument("--out", type=Path, default=None, help="results markdown (default: print only)")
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
    for size, rows in args.variants:
        where = "whole crop" if rows is None else \
            f"rows {rows[0]:g}:{rows[1]:g} ({rows[0] * 375:.0f}-{rows[1] * 375:.0f} of 375)"
        default = " (the default input)" if size == DEFAULT_SIZE else ""
        variants.append((f"{size[0]}x{size[1]}{default}, {where}", detector(size, rows)))
    results = {name: {"found": 0, "of_reference": 0, "labelled": 0, "ms": []} for name, _ in variants}
    n_labels = sum(len(img.labels) for img in images)
    ref_total = 0
    for img in images:
        ref_boxes = None
        for name, det in variants:  # interleaved, so machine load hits every variant alike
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
    h, w = images[0].pixels.shape[:2]
    lines = [
        f"# Vehicles on 16:9 crops of KITTI frames ({dt.date.today().isoformat()})", "",
        f"Command: `.venv/bin/python -m bench.bench_wide_crop {' '.join(sys.argv[1:] if argv is None else argv)}`; "
        f"{len(images)} images (3 KITTI object, 5 KITTI 06 colour, the rest grey kitti-mini 06), centred 16:9 "
        f"crops (667x375 of a 1242x375 frame, {w}x{h} of the first one), detector "
        f"{reference.describe().rsplit(',', 1)[0]} at every size, one thread, "
        f"car/truck/bus at score >= {SCORE}; load average {os.getloadavg()[0]:.1f} at the end (shared machine: "
        "read the ms as ratios).", "",
        f"| variant | vehicles found | of the reference's {ref_total} (IoU >= 0.5) | labelled KITTI boxes "
        f"({n_labels}) | ms per image, median |",
        "|---|---|---|---|---|",
    ]
    for name, _ in variants:
        r = results[name]
        lines.append(f"| {name} | {r['found']} | {r['of_reference']} | {r['labelled']} | "
                     f"{statistics.median(r['ms']):.1f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)
        print(f"results written to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
