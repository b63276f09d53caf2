"""Detector benchmark: speed per KITTI frame and accuracy of each inference variant, side by side.

Run from the repository root:
``.venv/bin/python -m bench.bench_detector [--repeats 20] [--sizes 256x832 ...] [--synth-sequence DIR]``

Variants (one thread each): torch eager fp32 (``Detector(optimise="eager")``), torch bf16 (the oneDNN-fused
bf16 graph, ``optimise="bf16"``, the default on CPUs with AMX or AVX512-BF16), torch compiled (inductor fp32,
``optimise="compile"``; minutes to build the first time), torch INT8 (torchao PT2E with the x86 quantizer,
calibrated on synthetic frames; skipped without torchao) and onnxruntime on the shipped file.
``--variants`` picks some; the default is eager, bf16 and onnxruntime.

Measures, on a KITTI-shaped colour frame (1242x375), the full ``Detector.detect`` call (letterbox, network,
decoding, NMS), interleaved round by round; then recall of the labelled KITTI Car/Truck boxes (IoU >= 0.5,
any of car/truck/bus), recall on a synthetic sequence's truth (``--synth-sequence``), and box agreement with
the first variant on real frames: the kitti06_color and KITTI object colour frames, plus the grey KITTI 06
frames of data/kitti-mini when present. Writes ``bench/results/detector-<date>.md`` and prints it.
Needs ../shared (or $MOPP_SHARED) for the images.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from services.detector.detect import DEFAULT_SIZE, Detector, as_bgr, box_iou, letterbox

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


VARIANTS = ("torch eager", "torch bf16", "torch compiled", "torch int8", "onnxruntime")
DEFAULT_VARIANTS = ("torch eager", "torch bf16", "onnxruntime")
FORMS = {"torch eager": "eager", "torch bf16": "bf16", "torch compiled": "compile", "torch int8": "eager"}


def synthetic_calibration(size: tuple[int, int], frames: int = 64) -> list[torch.Tensor]:
    """Letterboxed left images of a short synthetic drive (frames the project may ship, not KITTI)."""
    import tempfile

    from mopp.synth.writer import SynthParams, render_sequence
    from services.detector.detect import as_bgr, letterbox

    with tempfile.TemporaryDirectory(prefix="bench-det-calib-") as tmp:
        seq = render_sequence(tmp, SynthParams(route="short", frames=2 * frames), progress=False).sequence_dir
        paths = sorted((seq / "image_0").glob("*.png"))[::2]
        return [torch.from_numpy(letterbox(as_bgr(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)), size)[0][None])
                for p in paths]


# Left in float by the INT8 recipe: quantising the stem and the first stride-2 block costs 22-24 recall points
# (docs/detector.md); the score and box convolutions stay float so that scores keep their precision.
INT8_FLOAT_MODULES = ("backbone.stem", "backbone.dark2.0") + tuple(
    f"head.{level}.{conv}" for level in range(3) for conv in ("cls_pred", "reg_pred", "obj_pred"))


def quantise_int8(detector: Detector, calibration: list[torch.Tensor]) -> None:
    """Replace the detector's module by an INT8 one: torchao PT2E with the x86 inductor quantizer (per-channel
    weights), :data:`INT8_FLOAT_MODULES` left in float, compiled."""
    import torch._inductor.config as inductor_config
    import torchao.quantization.pt2e.quantizer.x86_inductor_quantizer as xiq
    from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e

    inductor_config.freezing = True
    with torch.no_grad():
        exported = torch.export.export(detector._model.eval(), (calibration[0],)).module()
        quantizer = xiq.X86InductorQuantizer()
        quantizer.set_global(xiq.get_default_x86_inductor_quantization_config())
        for name in INT8_FLOAT_MODULES:
            quantizer.set_module_name_qconfig(name, None)
        prepared = prepare_pt2e(exported, quantizer)
        for image in calibration:
            prepared(image)
        detector._model = torch.compile(convert_pt2e(prepared))
        detector._model(calibration[0].contiguous(memory_format=torch.channels_last))


def make_variant(variant: str, size: tuple[int, int], calibration) -> Detector | None:
    """A 1-thread detector for ``variant``, or None when its library is missing (int8 needs torchao)."""
    if variant == "onnxruntime":
        return Detector(size=size, threads=1, backend="onnxruntime", classes=MATCHABLE)
    detector = Detector(size=size, threads=1, classes=MATCHABLE, optimise=FORMS[variant])
    if detector.fast is not None and not detector.fast.wait():
        raise SystemExit(f"bench_detector: building {variant} failed: {detector.fast.error}")
    if variant == "torch int8":
        try:
            quantise_int8(detector, calibration(size))
        except ImportError:
            return None
    return detector


def time_side_by_side(detectors: dict[str, Detector], image: np.ndarray, repeats: int, bar) -> dict:
    """Interleaved timing (each variant once per round, so load changes hit all alike): median ms of the
    full ``detect`` call and of the network alone (``raw_outputs`` on the letterboxed frame)."""
    batch = letterbox(as_bgr(image), next(iter(detectors.values())).size)[0][None]
    for detector in detectors.values():
        for _ in range(3):
            detector.detect(image)
    wall = {name: ([], []) for name in detectors}
    for _ in range(repeats):
        for name, detector in detectors.items():
            t0 = time.perf_counter()
            detector.detect(image)
            t1 = time.perf_counter()
            detector.raw_outputs(batch)
            wall[name][0].append(1e3 * (t1 - t0))
            wall[name][1].append(1e3 * (time.perf_counter() - t1))
        bar.update(1)
    return {name: (float(np.median(full)), float(np.median(net))) for name, (full, net) in wall.items()}


def real_frames(shared: Path) -> list[np.ndarray]:
    """Real street frames for box agreement: KITTI colour frames, and grey KITTI 06 frames when stored."""
    data = shared / "data" / "detector"
    paths = sorted((data / "kitti06_color").glob("*.png")) + sorted((data / "kitti_object" / "image_2").glob("*.png"))
    frames = [cv2.imread(str(p)) for p in paths]
    grey = sorted((shared / "data" / "kitti-mini" / "sequences" / "06" / "image_0").glob("*.png"))
    return frames + [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in grey]


def agreement(reference: list[list], other: list[list]) -> float:
    """Share of reference boxes (all images) matched by a same-class box of ``other`` with IoU >= 0.5."""
    matched = total = 0
    for ref, oth in zip(reference, other):
        boxes = np.array([d.box for d in oth]).reshape(-1, 4)
        for d in ref:
            total += 1
            if len(boxes):
                ious = box_iou(np.array(d.box), boxes)
                best = int(ious.argmax())
                matched += int(ious[best] >= 0.5 and oth[best].cls == d.cls)
    return matched / max(total, 1)


def synthetic_recall(detector: Detector, seq: Path | None, every: int = 8) -> tuple[int, int]:
    """Truth vehicles >= 40 px wide and >= 70 % visible found (IoU >= 0.5) on every ``every``-th frame."""
    if seq is None:
        return 0, 0
    import json

    from bench.synth_eval import _greedy_match

    doc = json.loads((seq / "vehicles.json").read_text())
    found = total = 0
    for path in sorted((seq / "image_0").glob("*.png"))[::every]:
        truth = [g["box"] for g in doc["frames"].get(str(int(path.stem)), [])
                 if g["box"][2] - g["box"][0] >= 40 and g["visible_fraction"] >= 0.7]
        dets = detector.detect(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        total += len(truth)
        found += len(_greedy_match(truth, [d.box for d in dets], 0.5))
    return found, total


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20, help="timed rounds per size")
    parser.add_argument("--sizes", nargs="+", type=parse_size, default=[DEFAULT_SIZE, (320, 1024)])
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=VARIANTS)
    parser.add_argument("--synth-sequence", type=Path, default=None,
                        help="a rendered synthetic sequence (sequences/NN) for recall on its truth")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "results")
    parser.add_argument("--name", default=None, help="results file name (default detector-<date>.md)")
    args = parser.parse_args(argv)
    data = shared_root() / "data" / "detector"
    frame = cv2.imread(str(data / "kitti_object" / "image_2" / "000001.png"))
    calibration = functools.lru_cache(maxsize=4)(synthetic_calibration)
    real = real_frames(shared_root())
    rows = []
    with tqdm(total=len(args.sizes) * args.repeats, unit="round", desc="timing") as bar:
        for size in args.sizes:
            detectors = {v: d for v in args.variants if (d := make_variant(v, size, calibration)) is not None}
            timing = time_side_by_side(detectors, frame, args.repeats, bar)
            reference = [detectors[next(iter(detectors))].detect(img) for img in real]
            for name, detector in detectors.items():
                found, labelled, _ = labelled_recall(detector, data / "kitti_object")
                boxes = [detector.detect(img) for img in real]
                rows.append((size, name, timing[name], f"{found}/{labelled}",
                             synthetic_recall(detector, args.synth_sequence),
                             (agreement(reference, boxes), agreement(boxes, reference), sum(map(len, boxes)))))
    today = datetime.date.today().isoformat()
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = [
        f"# Detector benchmark, {today}",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load} at the end (shared with "
        f"other jobs). torch {torch.__version__}, one thread everywhere. Frame: KITTI object 000001 "
        f"(1242x375, colour), full `Detector.detect` call (letterbox, network, decoding, NMS) and the network "
        f"alone (`raw_outputs` on the letterboxed frame), {args.repeats} interleaved rounds (each variant once "
        "per round, so load changes hit all alike) after 3 warm-up calls; medians.",
        "",
        "Recall: labelled KITTI object Car/Truck boxes found with IoU >= 0.5 (car/truck/bus, score >= 0.3); "
        f"synthetic: truth vehicles >= 40 px, >= 70 % visible, every 8th frame of {args.synth_sequence}. "
        f"Agreement on {len(real)} real frames (KITTI colour, and grey KITTI 06 where stored): share of the first "
        f"variant's ({args.variants[0]}) boxes that the variant matches (same class, IoU >= 0.5), and the "
        "share of the variant's boxes that the first variant matches; boxes: how many the variant found. "
        "INT8: torchao PT2E, x86 inductor quantizer, stem, first stride-2 block and score/box convolutions in "
        "float, calibrated on 64 frames of the built-in short synthetic drive.",
        "",
        "| input HxW | variant | median ms, detect | median ms, network | KITTI recall | synthetic recall "
        "| agreement (of first / of own) | boxes |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for size, name, (ms, net_ms), recall, (sf, st), (agree, back, count) in rows:
        synth = f"{sf}/{st} ({sf / st:.1%})" if st else "-"
        lines.append(f"| {size[0]}x{size[1]} | {name} | {ms:.1f} | {net_ms:.1f} | {recall} | {synth} "
                     f"| {agree:.1%} / {back:.1%} | {count} |")
    lines += ["", f"Reproduce: `.venv/bin/python -m bench.bench_detector {' '.join(argv)}`", ""]
    report = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    target = args.out / (args.name or f"detector-{today}.md")
    target.write_text(report)
    print(report)
    print(f"written to {target}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
