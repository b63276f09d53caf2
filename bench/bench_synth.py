"""Benchmark of the synthetic town: render speed, and how well the shipped detector finds its vehicles.

Renders the default sequence (``mopp synth`` defaults) into a temporary folder with the real writer, then runs
YOLOX-Nano (``services.detector.detect.Detector`` when present, else onnxruntime on the shipped ONNX file)
on the left images and matches detections to the ground-truth boxes of vehicles.json.

Detection rate: ground-truth vehicles at least ``--min-width`` px wide and ``--min-visible`` visible, matched
by a car/truck detection with IoU >= 0.5 and score >= 0.3 (one detection per vehicle, greedy by IoU).
False positives: detections overlapping no vehicle (IoU < 0.3 with every ground-truth box, any size),
counted over all evaluated frames and, separately, on a sequence rendered with no vehicles at all.

    .venv/bin/python -m bench.bench_synth                       # full run, writes bench/results/synth-DATE.md
    .venv/bin/python -m bench.bench_synth --preview /tmp/p.png  # + mosaic (green truth, red detections)

Counts against the per-pass truth on a rendered sequence (``mopp synth`` output), with the per-class confusion
of detections and of counted tracks (``bench/synth_eval.py``); detections are cached in ``--cache``:

    .venv/bin/python -m bench.bench_synth --sequence-dir /work/data/synth00/sequences/00 \
        --cache /tmp/synth00.jsonl --out bench/results/synth-counts-00.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from mopp.synth.render import Renderer
from mopp.synth.route import ROUTES
from mopp.synth.writer import SynthParams, build_routes, build_town, render_sequence

ROOT = Path(__file__).resolve().parents[1]

MODEL = ROOT.parent / "shared" / "models" / "yolox_nano_coco.onnx"


def load_detector(size: tuple[int, int]):
    """A callable image -> list of (cls, score, (x1, y1, x2, y2)) at score >= 0.3, and its description."""
    try:
        from services.detector.detect import Detector

        det = Detector(size=size, score_threshold=0.3, classes=("car", "truck", "bus"), backend="onnxruntime")
        return (lambda img: [(d.cls, d.score, d.box) for d in det.detect(img)]), "services.detector Detector"
    except ImportError:
        return _ort_detector(size), "onnxruntime on " + str(MODEL)


def _ort_detector(size: tuple[int, int]):
    """Fallback: the preprocessing of docs/detector.md (BGR 0-255, top-left letterbox 114, NMS 0.45)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"])
    names = {2: "car", 5: "bus", 7: "truck"}
    h_in, w_in = size
    grids, strides = [], []
    for s in (8, 16, 32):
        gy, gx = np.meshgrid(np.arange(h_in // s), np.arange(w_in // s), indexing="ij")
        grids.append(np.stack([gx.ravel(), gy.ravel()], 1))
        strides.append(np.full(gx.size, s))
    grid, stride = np.concatenate(grids), np.concatenate(strides)[:, None]

    def run(img: np.ndarray):
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img
        r = min(h_in / bgr.shape[0], w_in / bgr.shape[1])
        canvas = np.full((h_in, w_in, 3), 114, np.float32)
        rs = cv2.resize(bgr, (int(bgr.shape[1] * r), int(bgr.shape[0] * r)), interpolation=cv2.INTER_LINEAR)
        canvas[: rs.shape[0], : rs.shape[1]] = rs
        raw = sess.run(None, {"images": canvas.transpose(2, 0, 1)[None]})[0][0]
        xy = (raw[:, :2] + grid) * stride
        wh = np.exp(raw[:, 2:4]) * stride
        scores = raw[:, 5:] * raw[:, 4:5]
        best = scores.argmax(1)
        sc = scores[np.arange(len(best)), best]
        keep = np.isin(best, list(names)) & (sc >= 0.3)
        boxes = np.concatenate([xy - wh / 2, xy + wh / 2], 1)[keep] / r
        sc, best = sc[keep], best[keep]
        out = []
        for i in np.argsort(-sc):
            if all(iou(boxes[i], o[2]) <= 0.45 for o in out):
                out.append((names[int(best[i])], float(sc[i]), tuple(boxes[i])))
        return out

    return run


def iou(a, b) -> float:
    """IoU of two xyxy boxes."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def match_frame(truth: list[dict], dets: list, min_width: float, min_visible: float) -> dict:
    """Greedy IoU matching of one frame: eligible truths found/missed, class agreement, false positives."""
    truth = [t for t in truth if t["class"] in ("car", "truck")]  # the town also has stop signs
    eligible = [
        t for t in truth if t["box"][2] - t["box"][0] >= min_width and t["visible_fraction"] >= min_visible
    ]
    pairs = sorted(
        ((iou(t["box"], d[2]), ti, di) for ti, t in enumerate(eligible) for di, d in enumerate(dets)),
        reverse=True,
    )
    used_t, used_d, found, same_class = set(), set(), 0, 0
    for v, ti, di in pairs:
        if v < 0.5:
            break
        if ti in used_t or di in used_d:
            continue
        used_t.add(ti), used_d.add(di)
        found += 1
        same_class += int(
            dets[di][0] == eligible[ti]["class"]
            or (dets[di][0] == "bus" and eligible[ti]["class"] == "truck")
        )
    fp = sum(1 for d in dets if all(iou(t["box"], d[2]) < 0.3 for t in truth))
    missed = [t for ti, t in enumerate(eligible) if ti not in used_t]
    return {
        "eligible": len(eligible),
        "found": found,
        "same_class": same_class,
        "fp": fp,
        "missed": missed,
        "by_class": {
            c: (
                sum(1 for t in eligible if t["class"] == c),
                sum(1 for ti, t in enumerate(eligible) if ti in used_t and t["class"] == c),
            )
            for c in ("car", "truck")
        },
    }


def render_timing(params: SynthParams, frames: list[int]) -> list[float]:
    """Per-image render time (ms, one process, textures already warm) on ``frames`` of the route."""
    town_route, route = build_routes(params)
    renderer = Renderer(build_town(params, town_route))
    for f in frames:
        renderer.render(route.poses[f])
    times = []
    for f in frames:
        t = time.perf_counter()
        renderer.render(route.poses[f])
        times.append((time.perf_counter() - t) * 1000)
    return times


def preview(seq: Path, doc: dict, detect, frames: list[int], out: Path) -> None:
    """Mosaic of ``frames`` (left images): truth boxes green (thin: not eligible), detections red."""
    tiles = []
    for f in frames:
        img = cv2.imread(str(seq / "image_0" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
        vis = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        for t in doc["frames"].get(str(f), []):
            x1, y1, x2, y2 = t["box"]
            cv2.rectangle(
                vis, (x1, y1), (x2 - 1, y2 - 1), (0, 200, 0), 2 if t["visible_fraction"] >= 0.7 else 1
            )
            cv2.putText(
                vis,
                f"{t['class']} {t['visible_fraction']:.2f}",
                (x1 + 2, y1 + 14),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (0, 200, 0),
                1,
                cv2.LINE_AA,
            )
        for cls, score, box in detect(img):
            x1, y1, x2, y2 = (int(round(v)) for v in box)
            cv2.rectangle(vis, (x1, y1), (x2, y2), (0, 0, 255), 1)
            cv2.putText(
                vis,
                f"{cls} {score:.2f}",
                (x1 + 2, y2 - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (0, 0, 255),
                1,
                cv2.LINE_AA,
            )
        cv2.putText(vis, f"frame {f}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 1, cv2.LINE_AA)
        tiles.append(vis)
    if len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + 2]) for i in range(0, len(tiles), 2)]
    cv2.imwrite(str(out), np.vstack(rows))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--route", default="default", choices=sorted(ROUTES), help="built-in route (default: default)")
    ap.add_argument("--frames", type=int, default=None, help="limit the sequence (default: the full route)")
    ap.add_argument("--eval-every", type=int, default=2, help="run the detector on every K-th frame")
    ap.add_argument("--size", default="256x832", help="detector input HxW (multiples of 32)")
    ap.add_argument("--min-width", type=float, default=40.0)
    ap.add_argument("--min-visible", type=float, default=0.7)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--preview", type=Path, default=None, help="save a mosaic of frames with boxes here")
    ap.add_argument("--preview-frames", default="", help="comma-separated frames for the mosaic")
    ap.add_argument(
        "--out", type=Path, default=None, help="results markdown (default bench/results/synth-DATE.md)"
    )
    ap.add_argument("--no-results", action="store_true", help="do not write the markdown file")
    ap.add_argument("--sequence-dir", type=Path, default=None,
                    help="count a rendered sequence (sequences/NN) against its truth instead of rendering one")
    ap.add_argument("--cache", type=Path, default=None, help="detections cache (JSON lines) for --sequence-dir")
    ap.add_argument("--keyframe-every", type=int, default=10, help="edge length in frames for --sequence-dir")
    ap.add_argument("--classes", default="car,truck", help="counted classes for --sequence-dir (COCO names)")
    ap.add_argument("--backend", default="onnxruntime", choices=("torch", "onnxruntime"),
                    help="detector backend for --sequence-dir (same network; onnxruntime is faster)")
    ap.add_argument("--list-tracks", default=None, metavar="CLASS",
                    help="with --sequence-dir: list the counted tracks on every truth pass of CLASS (e.g. truck)")
    args = ap.parse_args(argv)
    shown = sys.argv[1:] if argv is None else argv
    if args.sequence_dir is not None:
        return count_main(args, shown)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    params = SynthParams(seed=args.seed, frames=args.frames, route=args.route)
    detect, det_name = load_detector(size)
    with tempfile.TemporaryDirectory(prefix="bench-synth-") as tmp:
        t0 = time.perf_counter()
        result = render_sequence(tmp, params, force=True, workers=args.workers, progress=True)
        total_s = time.perf_counter() - t0
        seq = result.sequence_dir
        doc = json.loads((seq / "vehicles.json").read_text())
        n = result.frames
        evaluated = list(range(0, n, args.eval_every))
        totals = {"eligible": 0, "found": 0, "same_class": 0, "fp": 0}
        by_class = {"car": [0, 0], "truck": [0, 0]}
        missed_widths = []
        det_ms = []
        for i, f in enumerate(evaluated):
            img = cv2.imread(str(seq / "image_0" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            t = time.perf_counter()
            dets = detect(img)
            det_ms.append((time.perf_counter() - t) * 1000)
            m = match_frame(doc["frames"].get(str(f), []), dets, args.min_width, args.min_visible)
            for k in totals:
                totals[k] += m[k]
            for c, (e, fnd) in m["by_class"].items():
                by_class[c][0] += e
                by_class[c][1] += fnd
            missed_widths += [t["box"][2] - t["box"][0] for t in m["missed"]]
            if i % 25 == 0:
                rate = totals["found"] / max(totals["eligible"], 1)
                print(f"detect {i + 1}/{len(evaluated)} frames, rate so far {rate:.1%}", flush=True)
        if args.preview is not None:
            pf = [int(v) for v in args.preview_frames.split(",") if v] or [
                int(v) for v in np.linspace(0, n - 1, 8)
            ]
            preview(seq, doc, detect, pf, args.preview)
            print(f"preview written to {args.preview}")
    # False positives on a street without any vehicle (short sequence, every 6th frame of the route).
    with tempfile.TemporaryDirectory(prefix="bench-synth-empty-") as tmp:
        empty = render_sequence(
            tmp,
            SynthParams(seed=args.seed, vehicles=0, frames=args.frames, route=args.route),
            workers=args.workers,
            progress=False,
        )
        empty_frames = list(range(0, empty.frames, 6))
        empty_fp = sum(
            len(
                detect(cv2.imread(str(empty.sequence_dir / "image_0" / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE))
            )
            for f in empty_frames
        )
    timing = render_timing(params, list(range(0, n, max(n // 40, 1))))
    rate = totals["found"] / max(totals["eligible"], 1)
    lines = [
        f"# Synthetic town benchmark ({dt.date.today().isoformat()})",
        "",
        f"Command: `.venv/bin/python -m bench.bench_synth{' ' + ' '.join(shown) if shown else ''}`; "
        f"machine: {cv2.getNumberOfCPUs()} CPUs (shared with other work, so times are indicative).",
        "",
        "| measure | value |",
        "|---|---|",
        f"| frames (stereo pairs) | {n} |",
        f"| total render + write, {args.workers} worker(s), incl. town and PNG writing | {total_s:.1f} s |",
        f"| per stereo pair (total / frames) | {1000 * total_s / n:.0f} ms |",
        f"| per image, one process, warm textures: median (p90) | {statistics.median(timing):.1f} "
        f"({np.percentile(timing, 90):.1f}) ms |",
        f"| detector | {det_name}, input {args.size}, {statistics.median(det_ms):.0f} ms/frame median |",
        f"| evaluated frames | {len(evaluated)} (every {args.eval_every}) |",
        f"| eligible vehicles (>= {args.min_width:.0f} px wide, >= {args.min_visible:.0%} visible) | "
        f"{totals['eligible']} |",
        f"| **detection rate** (IoU >= 0.5, score >= 0.3) | **{rate:.1%}** |",
        f"| route, seed | {args.route}, {args.seed} |",
        f"| cars found / eligible | {by_class['car'][1]} / {by_class['car'][0]} "
        f"({by_class['car'][1] / max(by_class['car'][0], 1):.1%}) |",
        f"| trucks found / eligible | {by_class['truck'][1]} / {by_class['truck'][0]} "
        f"({by_class['truck'][1] / max(by_class['truck'][0], 1):.1%}) |",
        f"| matched with the right class (truck: truck, bus) | {totals['same_class']} / {totals['found']} |",
        f"| false positives (no vehicle within IoU 0.3), all evaluated frames | {totals['fp']} |",
        f"| false positives on {len(empty_frames)} frames of the town without vehicles | {empty_fp} |",
        f"| missed eligible widths (px), median | "
        f"{statistics.median(missed_widths) if missed_widths else 0:.0f} |",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_results:
        out = args.out or ROOT / "bench" / "results" / f"synth-{dt.date.today().isoformat()}.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"results written to {out}")
    return 0


def count_main(args: argparse.Namespace, shown: list[str]) -> int:
    """``--sequence-dir``: counts before/after the issue-12 counting rules, and both confusion tables."""
    from bench.synth_eval import CACHE_CLASSES, CACHE_SCORE, count_report, detect_sequence
    from services.detector.detect import Detector

    seq = args.sequence_dir
    if not (seq / "vehicles.json").is_file():
        print(f"bench_synth: {seq} has no vehicles.json (not a finished mopp synth sequence)", file=sys.stderr)
        return 2
    size = tuple(int(v) for v in args.size.lower().split("x"))
    detector = Detector(size=size, score_threshold=CACHE_SCORE, classes=CACHE_CLASSES, backend=args.backend,
                        threads=1)
    cache = args.cache or Path(tempfile.gettempdir()) / f"bench-synth-{seq.parent.parent.name}-{args.size}.jsonl"
    dets = detect_sequence(seq, cache, detector.detect)
    # The rules before issue 12: plain majority class, no height check, counted on confirmation.
    before = {"class_confusion": None, "ground": None, "min_count_width": 0.0, "wide_hits": 0, "nested_fraction": None}
    classes = tuple(c.strip() for c in args.classes.split(",") if c.strip())
    before_lines, _ = count_report(seq, dets, classes, keyframe_every=args.keyframe_every, **before)
    no_nested_lines, _ = count_report(seq, dets, classes, keyframe_every=args.keyframe_every,
                                      list_tracks=args.list_tracks, nested_fraction=None)
    after_lines, _ = count_report(seq, dets, classes, keyframe_every=args.keyframe_every,
                                  list_tracks=args.list_tracks)
    lines = [
        f"# Synthetic counts against per-pass truth ({dt.date.today().isoformat()})", "",
        f"Command: `.venv/bin/python -m bench.bench_synth {' '.join(shown)}`; sequence {seq}, "
        f"{len(dets)} frames, detector {detector.describe()}, keyframes every {args.keyframe_every} "
        "frames (SLAM-free edges).", "",
        "## Before (majority class, counted on confirmation)", "", *before_lines, "",
        "## Without the nested-truck rule (height check, class confusion, two wide hits)", "",
        *no_nested_lines, "",
        "## After (default EdgeCounter: height check, class confusion, two wide hits, nested trucks)", "",
        *after_lines,
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_results:
        out = args.out or ROOT / "bench" / "results" / f"synth-counts-{dt.date.today().isoformat()}.md"
        out.write_text(text)
        print(f"results written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
