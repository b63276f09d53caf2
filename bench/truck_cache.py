"""Detections with stereo points over a rendered synthetic sequence, cached as JSON lines (the service's view).

    python -m bench.truck_cache --sequence DIR/sequences/00 --cache /tmp/dets.jsonl

Each line: ``[frame, [[cls, score, x1, y1, x2, y2, px, py, pz or null...], ...]]``: what the detector service
hands its counter (default form and input, counted classes, score >= 0.1, the band rule's rows, stereo points by
``sightings.locate``). An interrupted run resumes after the last complete line.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2

from services.detector.sightings import LocatedDetection, locate
from services.detector.state import DetectorSettings, input_band, load_detector
from shared.kitti import read_calibration

CAMERA_HEIGHT = 1.65  # the synthetic town's camera (Calibration.camera_height of its replay)


def read_cache(path: Path) -> dict[int, list[LocatedDetection]]:
    out: dict[int, list[LocatedDetection]] = {}
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            frame, dets = json.loads(line)
        except ValueError:
            continue  # a line cut by an interrupted run
        out[int(frame)] = [LocatedDetection(c, float(s), (x1, y1, x2, y2), None if p is None else tuple(p))
                           for c, s, x1, y1, x2, y2, p in dets]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    args = parser.parse_args(argv)
    frames = sorted(args.sequence.glob("image_0/*.png"))
    first = cv2.imread(str(frames[0]), cv2.IMREAD_GRAYSCALE)
    camera = read_calibration(args.sequence / "calib.txt", first.shape[1], first.shape[0])
    settings = DetectorSettings()
    detector = load_detector(settings)
    detector.rows = input_band(settings, camera, first.shape, CAMERA_HEIGHT)
    print("network:", detector.describe(), "rows:", detector.rows, flush=True)
    done = read_cache(args.cache)
    with args.cache.open("a") as out:
        for k, path in enumerate(frames):
            index = int(path.stem)
            if index in done:
                continue
            left = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            right = cv2.imread(str(args.sequence / "image_1" / path.name), cv2.IMREAD_GRAYSCALE)
            located = locate(detector.detect(left), left, right, camera)
            out.write(json.dumps([index, [[d.cls, round(d.score, 4), *(round(v, 2) for v in d.box),
                                           None if d.point is None else [round(v, 3) for v in d.point]]
                                          for d in located]]) + "\n")
            if k % 500 == 0:
                print(f"{k}/{len(frames)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
