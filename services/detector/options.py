"""The detector's model options and their validators, shared by the service and ``mopp detect``.

No torch, OpenCV or model import at module level: building the parser must stay cheap, so that
``mopp detect --help`` and ``mopp detector --help`` answer at once; the validators import the model
code when an option is actually parsed.
"""

from __future__ import annotations

import argparse

from services.detector.defaults import DEFAULT_CLASSES, DEFAULT_SIZE, OPTIMISE_CHOICES, CountRule
from shared.service_options import add_state_argument, service_parser

NAME = "detector"
DESCRIPTION = "Vehicle detector and per-edge counter service."


def parse_size(text: str) -> tuple[int, int]:
    """``"256x832"`` -> ``(256, 832)``; argparse error unless two multiples of 32."""
    from services.detector.detect import validate_size

    try:
        h, w = (int(v) for v in text.lower().split("x"))
        return validate_size((h, w))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected HxW with multiples of 32, e.g. 256x832 ({exc})") from None


def parse_classes(text: str) -> tuple[str, ...]:
    from services.detector.detect import validate_classes

    try:
        return validate_classes([c.strip() for c in text.split(",") if c.strip()])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_rows(text: str) -> tuple[float, float]:
    """``"0.27:1"`` -> ``(0.27, 1.0)``; argparse error unless two fractions with 0 <= top < bottom <= 1."""
    from services.detector.detect import validate_rows

    try:
        rows = validate_rows(tuple(float(v) for v in text.split(":")))
    except ValueError:
        rows = None
    if rows is None:
        raise argparse.ArgumentTypeError(f"expected TOP:BOTTOM, fractions of the image height with "
                                         f"0 <= TOP < BOTTOM <= 1 (e.g. 0.27:1), got {text!r}")
    return rows


def parse_optimise(text: str) -> str:
    """An ``--optimise`` form; argparse error for an unknown one, or for bf16 on a CPU without it."""
    import torch

    from services.detector.acceleration import resolve_optimise

    try:
        resolve_optimise(text, torch.device("cpu"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def parse_threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threshold must be a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"--threshold must be in [0, 1], got {value}")
    return value


def parse_camera_height(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--camera-height must be metres, got {text!r}") from None
    if not 0.0 < value < 100.0:
        raise argparse.ArgumentTypeError(f"--camera-height must be in (0, 100) m, got {value}")
    return value


def parse_threads(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threads must be a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"--threads must be >= 1, got {value}")
    return value


def add_model_arguments(parser: argparse.ArgumentParser, threads: int | None = None) -> None:
    """The model options with their validators, shared by ``mopp detect`` and the detector service."""
    parser.add_argument("--size", type=parse_size, default=DEFAULT_SIZE, metavar="HxW",
                        help=f"network input, multiples of 32 (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]})")
    parser.add_argument("--threshold", type=parse_threshold, default=0.3, metavar="T",
                        help="minimum score (default 0.3)")
    parser.add_argument("--classes", type=parse_classes, default=DEFAULT_CLASSES,
                        help="comma-separated COCO class names, any of the 80, e.g. 'car,truck,person,stop sign' "
                             "(default car,truck)")
    parser.add_argument("--backend", choices=("torch", "onnxruntime"), default="torch")
    parser.add_argument("--optimise", type=parse_optimise, default="auto", metavar="|".join(OPTIMISE_CHOICES),
                        help="torch: auto (default: a start-up probe, cached per machine, picks the fastest form "
                             "whose boxes agree with eager fp32), eager (fp32), channels-first, onednn (oneDNN "
                             "Graph fp32), onnxruntime (the torch module exported at start), bf16 (oneDNN-fused "
                             "bf16 graph, CPUs with AMX or AVX512-BF16), compile (inductor fp32, built in the "
                             "background, eager until ready)")
    parser.add_argument("--rows", type=parse_rows, default=None, metavar="TOP:BOTTOM",
                        help="give the network only this band of the image height (fractions), boxes still in "
                             "whole-image pixels (default: the detector service takes the band rule's, from the "
                             "calibration's horizon and the camera height, docs/detector.md; mopp detect the "
                             "whole image), e.g. 0.35:0.8 for a 16:9 street camera")
    parser.add_argument("--threads", type=parse_threads, default=threads,
                        help=f"CPU threads for inference (default {threads or 'torch default'})")


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The detector service's own options (the model's, the counting rule's, the state directory)."""
    add_model_arguments(parser, threads=1)
    parser.add_argument("--rule", default=CountRule.TRACKED.value, choices=[r.value for r in CountRule],
                        help="counting rule (default %(default)s)")
    parser.add_argument("--camera-height", type=parse_camera_height, default=None, metavar="M",
                        help="the camera's height above the road in metres, for the band rule and the height "
                             "check (default: the source's, from the calibration; KITTI and the synthetic town "
                             "give 1.65; unknown: whole image, no height check)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--with-detections", action="store_true",
                        help="attach per-frame boxes to each edge message (for pictures)")
    add_state_argument(parser)


def parser() -> argparse.ArgumentParser:
    """``mopp detector``'s whole command line (the bus and runtime flags included)."""
    return service_parser(NAME, add_service_arguments, DESCRIPTION)
