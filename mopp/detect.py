"""``mopp detect IMAGE...``: run the vehicle detector on image files.

Prints a table per image, or with ``--json`` one JSON object per line:
``{"image": path, "detections": [{"class": "car", "score": 0.81, "box": [x1, y1, x2, y2]}, ...]}``.
``--draw OUTDIR`` also writes each image annotated with its boxes as ``OUTDIR/<name>.png``.
An unreadable image is reported on stderr and skipped; the exit code is then 1 (after the other images).

Images above :data:`MAX_IMAGE_PIXELS` (50 megapixels, e.g. 8660x5773; a KITTI frame has 0.47) are
refused the same way, before they are decoded: the network sees at most a few hundred thousand pixels
anyway, and a 20000x20000 PNG would take ~10 s and 2.6 GB to decode. The size comes from the file's
header, read by Pillow's lazy open; a file whose size Pillow cannot read is refused undecoded.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from services.detector.options import add_model_arguments
from shared.progress import progress_bar

if TYPE_CHECKING:  # torch, OpenCV and numpy load when images are read, not for --help
    import numpy as np

    from services.detector.detect import Detection

# BGR colours per class for --draw.
CLASS_COLOURS = {
    "car": (0, 200, 0), "truck": (0, 128, 255), "bus": (255, 128, 0), "motorcycle": (200, 0, 200),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp detect", description="Detect vehicles in image files.")
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="image files (PNG, JPEG, ...)")
    parser.add_argument("--json", action="store_true", help="one JSON object per image and line")
    parser.add_argument("--draw", metavar="OUTDIR", type=Path, help="write annotated PNGs into OUTDIR")
    add_model_arguments(parser)
    return parser


def detections_to_json(image: str, detections: list[Detection]) -> str:
    return json.dumps({
        "image": image,
        "detections": [
            {"class": d.cls, "score": round(d.score, 4), "box": [round(v, 1) for v in d.box]}
            for d in detections
        ],
    })


def detections_table(image: str, detections: list[Detection]) -> str:
    lines = [f"{image}: {len(detections)} detection(s)"]
    if detections:
        lines.append(f"  {'class':<11}{'score':>6}  {'x1':>7} {'y1':>7} {'x2':>7} {'y2':>7}")
        lines += [
            f"  {d.cls:<11}{d.score:6.2f}  " + " ".join(f"{v:7.1f}" for v in d.box) for d in detections
        ]
    return "\n".join(lines)


def draw_detections(image: np.ndarray, detections: list[Detection]) -> np.ndarray:
    """A BGR copy of ``image`` with each box and its ``class score`` label drawn."""
    import cv2
    import numpy as np

    from services.detector.detect import as_bgr

    out = np.ascontiguousarray(as_bgr(image)).copy()
    for d in detections:
        colour = CLASS_COLOURS.get(d.cls, (0, 0, 255))
        x1, y1, x2, y2 = (int(round(v)) for v in d.box)
        cv2.rectangle(out, (x1, y1), (x2, y2), colour, 2)
        cv2.putText(out, f"{d.cls} {d.score:.2f}", (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colour, 1, cv2.LINE_AA)
    return out


MAX_IMAGE_PIXELS = 50_000_000


def header_size(file) -> tuple[int, int] | None:
    """(width, height) from an image file's header, without decoding it; None when the format is unknown.

    Pillow's lazy open reads only the header and knows every format it decodes; a format it cannot size
    is refused rather than decoded to find out (a 9000x9000 Radiance .hdr took 2.18 GB that way, issue 22).
    A truncated or garbled header (a 6-byte ``GIF89a`` file) is None too, never an exception.
    """
    from PIL import Image

    limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None  # the size is checked here, against our own limit
    try:
        with Image.open(file) as image:  # lazy: the pixels are not read
            return image.size
    except Exception:  # UnidentifiedImageError, and whatever a broken header makes a plugin raise
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def _too_large(width: int, height: int) -> str | None:
    if width * height <= MAX_IMAGE_PIXELS:
        return None
    return (f"{width}x{height} is {width * height / 1e6:.0f} megapixels, above the limit of "
            f"{MAX_IMAGE_PIXELS / 1e6:.0f}; downscale it first")


def read_image(path: str) -> tuple[np.ndarray | None, str]:
    """Decode the image file at ``path``; returns ``(image, "")`` or ``(None, why it failed)``."""
    import cv2
    import numpy as np

    try:
        with open(path, "rb") as file:
            if not file.read(1):
                return None, "empty file"
            file.seek(0)
            size = header_size(file)
        if size is None:
            return None, "not an image whose size can be read before decoding (e.g. PNG, JPEG, BMP, TIFF, WebP)"
        if problem := _too_large(*size):
            return None, problem
        data = np.fromfile(path, dtype=np.uint8)  # not cv2.imread: it only warns, and not with the reason
    except OSError as exc:
        return None, exc.strerror or str(exc)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or image.size == 0:
        return None, "not a decodable image"
    if problem := _too_large(image.shape[1], image.shape[0]):
        return None, problem
    return image, ""


def main(argv: list[str]) -> int:
    """Entry point of ``mopp detect``; returns 0, or 1 when an image could not be read or written."""
    args = build_parser().parse_args(argv)
    import cv2
    import numpy as np

    from services.detector.detect import Detector

    detector = Detector(size=args.size, score_threshold=args.threshold, classes=args.classes,
                        threads=args.threads, backend=args.backend, optimise=args.optimise, rows=args.rows)
    if args.draw is not None:
        args.draw.mkdir(parents=True, exist_ok=True)
    failed = 0
    # The bar goes to stderr and only for many images, so stdout stays clean for --json consumers.
    for path in progress_bar(args.images, enabled=len(args.images) >= 10, unit="img"):
        image, problem = read_image(path)
        if image is None:
            print(f"mopp detect: cannot read image {path!r}: {problem}", file=sys.stderr)
            failed += 1
            continue
        if image.dtype == np.uint16:  # 16-bit PNGs: scale to the 0-255 range the network expects
            image = (image // 257).astype(np.uint8)
        detections = detector.detect(image)
        print(detections_to_json(path, detections) if args.json else detections_table(path, detections),
              flush=True)
        if args.draw is not None:
            target = args.draw / f"{Path(path).stem}.png"
            if not cv2.imwrite(str(target), draw_detections(image, detections)):
                print(f"mopp detect: cannot write {target}", file=sys.stderr)
                failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
