"""Side-by-side latency of every form of the detector network on this machine, with ratios to the fastest.

Forms (``Detector(optimise=...)``, one thread each, same weights): eager fp32 (channels-last), channels-first,
oneDNN Graph fp32, onnxruntime on the torch module exported at start, bf16 where the CPU has it in hardware,
inductor with ``--with-compile`` (its first build takes minutes), the shipped ONNX file in onnxruntime, and
``auto``, the default: what the start-up probe chose (probed afresh here, in a temporary cache, so its
choice is made under the same load as the table). Per size, ``--rounds`` interleaved rounds on a KITTI object
frame: the full ``detect`` call (letterbox, network, decoding, NMS) and the network alone (``raw_outputs``),
medians. Target (issue 21): the default <= 1.05x the fastest form.

    PYTHONPATH=$PWD .venv/bin/python -m bench.bench_detector_forms --out bench/results/detector-forms-2026-12-22.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from bench.bench_kitti_recall import instruction_sets
from services.detector.detect import Detector, letterbox
from services.detector.probe import candidate_forms, cpu_identity


def build(size: tuple[int, int], with_compile: bool, cache: Path) -> dict[str, Detector]:
    forms = candidate_forms(torch.device("cpu"))
    detectors = {form: Detector(size=size, threads=1, optimise=form) for form in forms}
    if with_compile:
        detectors["compile"] = Detector(size=size, threads=1, optimise="compile")
        detectors["compile"].fast.wait()
    detectors["onnxruntime, shipped file"] = Detector(size=size, threads=1, backend="onnxruntime")
    detectors["auto (default)"] = Detector(size=size, threads=1, probe_cache=cache / "probe.json")
    return detectors


def measure(detectors: dict[str, Detector], image: np.ndarray, rounds: int) -> dict[str, tuple[float, float]]:
    """``form -> (detect ms, network ms)``, medians of interleaved rounds."""
    batch = {name: letterbox(image, d.size)[0][None] for name, d in detectors.items()}
    full: dict[str, list[float]] = {name: [] for name in detectors}
    net: dict[str, list[float]] = {name: [] for name in detectors}
    for detector in detectors.values():  # warm-up
        detector.detect(image)
    for _ in range(rounds):
        for name, detector in detectors.items():
            start = time.perf_counter()
            detector.detect(image)
            middle = time.perf_counter()
            detector.raw_outputs(batch[name])
            full[name].append((middle - start) * 1e3)
            net[name].append((time.perf_counter() - middle) * 1e3)
    return {name: (statistics.median(full[name]), statistics.median(net[name])) for name in detectors}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="*", default=["256x832", "320x1024"])
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--with-compile", action="store_true", help="add inductor (minutes to build)")
    parser.add_argument("--image", type=Path, default=Path(os.environ.get("MOPP_SHARED", "../shared")) / "data" /
                        "detector" / "kitti_object" / "image_2" / "000001.png")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    image = cv2.imread(str(args.image))
    if image is None:
        raise SystemExit(f"bench_detector_forms: cannot read {args.image} (set MOPP_SHARED or --image)")
    torch.set_num_threads(1)
    model, _ = cpu_identity()
    lines = [f"# Detector forms side by side, {dt.date(2026, 12, 22)}", "",
             f"Machine: {model}, {os.cpu_count()} cores, **{instruction_sets()}** (no AMX machine was available: "
             f"the AMX half of issue 21's target is unmeasured). torch {torch.__version__}, one thread, "
             f"{args.rounds} interleaved rounds on `{args.image.name}`, medians. "
             f"`python -m bench.bench_detector_forms {' '.join(sys.argv[1:] if argv is None else argv)}`", ""]
    with tempfile.TemporaryDirectory() as cache:
        for text in args.sizes:
            size = tuple(int(v) for v in text.split("x"))
            load_before = os.getloadavg()[0]
            detectors = build(size, args.with_compile, Path(cache))
            times = measure(detectors, image, args.rounds)
            auto = detectors["auto (default)"]
            fastest_full = min(t[0] for t in times.values())
            fastest_net = min(t[1] for t in times.values())
            lines += [f"## {text} (load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after)", "",
                      f"auto: {auto.describe()}", "",
                      "| form | detect ms | ratio to fastest | network ms | ratio to fastest |",
                      "|---|---|---|---|---|"]
            for name, (full, net) in sorted(times.items(), key=lambda item: item[1][0]):
                lines.append(f"| {name} | {full:.1f} | {full / fastest_full:.2f}x | {net:.1f} | "
                             f"{net / fastest_net:.2f}x |")
            lines.append("")
            print("\n".join(lines[-len(times) - 6:]), flush=True)
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
