"""Count evaluation on a rendered synthetic sequence: detections and tracks against the truth of vehicles.json.

Used by ``bench/bench_synth.py --sequence-dir``. Three steps, each a plain function:

1. :func:`detect_sequence` runs the detector on every left image and caches the detections (score >= 0.1,
   every vehicle class) in a JSON-lines file next to nothing in the repository (path given by the caller), so
   that the counting rules can be re-run in seconds.
2. :func:`count_sequence` feeds the cached detections through the real :class:`EdgeCounter` with keyframes
   every ``keyframe_every`` frames (SLAM-free edge boundaries) and records, per confirmed track, which
   detection it matched on which frame.
3. :func:`detection_confusion` and :func:`track_confusion` compare detections and tracks with the truth boxes:
   truth class x detected class, plus misses, false positives and split tracks (several tracks on one pass).
"""

from __future__ import annotations

import json
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mopp.synth.truth import countable_frames, edge_counts, passes
from services.detector.box_tracking import iou_matrix
from services.detector.counting import EdgeCounter, GroundPlane, relabel_short_trucks
from services.detector.detect import Detection

CACHE_CLASSES = ("car", "truck", "bus", "motorcycle", "stop sign")
CACHE_SCORE = 0.1
# The synthetic town's camera (KITTI's: horizon row 185.2 of 376, 1.65 m up), as the detector service builds it
# from the calibration; the counter has no height check without one.
SYNTH_GROUND = GroundPlane(horizon_row=185.2, camera_height=1.65, image_rows=376)


def detect_sequence(seq_dir: Path, cache: Path, detect: Callable[[np.ndarray], list[Detection]],
                    every: int = 1, progress: bool = True) -> dict[int, list[Detection]]:
    """Detections of every ``every``-th left image of ``seq_dir``; read from ``cache`` when it holds them."""
    done = load_cache(cache) if cache.exists() else {}
    images = sorted((seq_dir / "image_0").glob("*.png"))
    todo = [p for p in images if int(p.stem) % every == 0 and int(p.stem) not in done]
    t0 = time.perf_counter()
    with cache.open("a") as out:
        for k, path in enumerate(todo):
            frame = int(path.stem)
            dets = detect(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
            done[frame] = dets
            out.write(json.dumps([frame, [[d.cls, round(d.score, 4), *(round(v, 1) for v in d.box)]
                                          for d in dets]]) + "\n")
            if progress and k % 200 == 0:
                rate = (time.perf_counter() - t0) / (k + 1)
                print(f"detect {k + 1}/{len(todo)} ({rate * 1000:.0f} ms/frame)", flush=True)
    return done


def load_cache(cache: Path) -> dict[int, list[Detection]]:
    out = {}
    for line in cache.read_text().splitlines():
        if not line.strip():
            continue
        try:
            frame, dets = json.loads(line)
        except ValueError:
            continue  # a line cut by an interrupted run: that frame is detected again
        out[int(frame)] = [Detection(c, float(s), (x1, y1, x2, y2)) for c, s, x1, y1, x2, y2 in dets]
    return out


@dataclass
class CountRun:
    """What counting a sequence gave: totals per class, and per confirmed track its matched boxes."""

    totals: dict[str, int]
    track_class: dict[int, str]  # counted (confirmed, class counted) track id -> class
    track_boxes: dict[int, list[tuple[int, tuple[float, float, float, float]]]]  # id -> (frame, box)
    track_detections: dict[int, list] = None  # id -> matched detections, in frame order
    duplicates: dict[int, int] = None  # not counted (nested-truck rule): id -> id of the counted track it lay in


def count_sequence(dets: dict[int, list[Detection]], n_frames: int, classes: Sequence[str],
                   keyframe_every: int = 10, **counter_args) -> CountRun:
    """Run :class:`EdgeCounter` (tracked rule) over the frames, keyframes every ``keyframe_every`` frames.

    Detections are filtered to ``classes`` first, as the detector service does (it asks the network for the
    counted classes only).
    """
    counter = EdgeCounter(classes=classes, **{"ground": SYNTH_GROUND, **counter_args})
    totals = dict.fromkeys(classes, 0)
    boxes: dict[int, list] = defaultdict(list)
    matched: dict[int, list] = defaultdict(list)
    for frame in range(n_frames):
        frame_dets = None if frame not in dets else [d for d in dets[frame] if d.cls in classes]
        counter.add_frame(frame, frame_dets)
        for track in counter.tracker.tracks:
            if track.last_frame == frame and track.last_detection is not None:
                boxes[track.track_id].append((frame, track.last_detection.box))
                matched[track.track_id].append(track.last_detection)
        if (frame + 1) % keyframe_every == 0 or frame == n_frames - 1:
            k = frame // keyframe_every
            for cls, n in counter.close_edge(k, k + 1, frame).counts.items():
                totals[cls] += n
    counted = {tid: cls for tid, cls in counter.counted_tracks.items() if cls in classes}
    duplicates = {tid: holder for tid, (_, holder) in counter.duplicate_tracks.items()}
    return CountRun(totals, counted, {tid: boxes[tid] for tid in [*counted, *duplicates]},
                    {tid: matched[tid] for tid in counted}, duplicates)


def truth_totals(doc: dict, n_frames: int, classes: Sequence[str], keyframe_every: int = 10) -> dict[str, int]:
    """Per-pass truth counts summed over the same edges as :func:`count_sequence`."""
    edges = [(k, k + 1, k * keyframe_every, min((k + 1) * keyframe_every - 1, n_frames - 1))
             for k in range((n_frames + keyframe_every - 1) // keyframe_every)]
    totals = dict.fromkeys(classes, 0)
    for counts in edge_counts(doc, edges, classes=classes).values():
        for cls, n in counts.items():
            totals[cls] += n
    return totals


def _truth_by_frame(doc: dict) -> dict[int, list[dict]]:
    return {int(f): boxes for f, boxes in doc["frames"].items()}


def detection_confusion(doc: dict, dets: dict[int, list[Detection]], min_score: float = 0.3,
                        min_width: float = 40.0, min_visible: float = 0.3) -> dict:
    """Per-frame matching (IoU >= 0.5, greedy by IoU) of detections >= ``min_score`` to truth boxes.

    Returns ``confusion[truth class][detected class or "missed"]`` over countable truth boxes (at least
    ``min_width`` px wide and ``min_visible`` visible), and ``false_positives[detected class]``: detections
    overlapping no truth box at all (IoU < 0.3, any size).
    """
    truth = _truth_by_frame(doc)
    confusion: dict[str, Counter] = defaultdict(Counter)
    false_pos: Counter = Counter()
    for frame, frame_dets in dets.items():
        frame_dets = [d for d in frame_dets if d.score >= min_score]
        gts = truth.get(frame, [])
        matches = _greedy_match([g["box"] for g in gts], [d.box for d in frame_dets], 0.5)
        ious = iou_matrix(np.array([g["box"] for g in gts], float).reshape(-1, 4), _boxes(frame_dets))
        for gi, g in enumerate(gts):
            if g["box"][2] - g["box"][0] < min_width or g["visible_fraction"] < min_visible:
                continue
            confusion[g["class"]][frame_dets[matches[gi]].cls if gi in matches else "missed"] += 1
        for di, d in enumerate(frame_dets):
            if ious.shape[0] == 0 or ious[:, di].max() < 0.3:
                false_pos[d.cls] += 1
    return {"confusion": {k: dict(v) for k, v in confusion.items()}, "false_positives": dict(false_pos)}


def _boxes(dets: Sequence[Detection]) -> np.ndarray:
    return np.array([d.box for d in dets], float).reshape(-1, 4)


def _greedy_match(truth_boxes: Sequence, det_boxes: Sequence, min_iou: float) -> dict[int, int]:
    """Truth index -> detection index, greedy by IoU."""
    ious = iou_matrix(np.array(truth_boxes, float).reshape(-1, 4), np.array(det_boxes, float).reshape(-1, 4))
    out: dict[int, int] = {}
    used: set[int] = set()
    for gi, di in zip(*np.unravel_index(np.argsort(-ious, axis=None), ious.shape)):
        if ious[gi, di] < min_iou:
            break
        if gi not in out and di not in used:
            out[int(gi)] = int(di)
            used.add(int(di))
    return out


def _pass_of(doc: dict, max_gap: int = 10) -> dict[tuple[int, int], tuple[int, int]]:
    """(vehicle id, frame) -> (vehicle id, pass number) over the frames the vehicle is in view at all."""
    seen: dict[int, list] = defaultdict(list)
    for frame, boxes in doc["frames"].items():
        for box in boxes:
            seen[int(box["id"])].append((int(frame), box["class"]))
    out = {}
    for vid, frames in seen.items():
        for k, one_pass in enumerate(passes(sorted(frames), max_gap)):
            for frame, _ in one_pass:
                out[(vid, frame)] = (vid, k)
    return out


def track_confusion(doc: dict, run: CountRun, min_iou: float = 0.3) -> dict:
    """Each counted track -> the truth pass it overlaps most often (IoU >= ``min_iou`` with its boxes).

    Returns ``confusion[truth class][track class]`` (one entry per counted track; truth class "none" for a
    track matching no vehicle, i.e. a false positive), ``split``: per truth class, the number of extra
    tracks on a pass already counted (one vehicle counted twice or more), the number of truth passes, and
    ``part``: tracks whose boxes cover less than half of their vehicle's box width (a truck's cab or cargo
    box counted on its own).
    """
    truth = _truth_by_frame(doc)
    pass_of = _pass_of(doc)
    vehicle_class = {int(v["id"]): v["class"] for v in [*doc["vehicles"], *doc.get("signs", [])]}
    confusion: dict[str, Counter] = defaultdict(Counter)
    tracks_per_pass: Counter = Counter()
    part: Counter = Counter()
    for tid, cls in run.track_class.items():
        votes, narrow = _pass_votes(truth, pass_of, run.track_boxes[tid], min_iou)
        if not votes:
            confusion["none"][cls] += 1
            continue
        key, n = votes.most_common(1)[0]
        truth_cls = vehicle_class[key[0]]
        confusion[truth_cls][cls] += 1
        tracks_per_pass[key] += 1
        if narrow[key] > n / 2:
            part[truth_cls] += 1
    split: Counter = Counter()
    for key, n in tracks_per_pass.items():
        split[vehicle_class[key[0]]] += n - 1  # a pass never countable in the truth: see "uncountable"
    countable = {pass_of[(vid, p[0][0])] for vid, frames in countable_frames(doc).items()
                 for p in passes(frames, 10) if len(p) >= 3}
    n_passes = Counter(vehicle_class[vid] for vid, _ in countable)
    uncountable: Counter = Counter()  # tracks on a vehicle pass the truth never counts (too hidden or small)
    for key, n in tracks_per_pass.items():
        if key not in countable:
            uncountable[vehicle_class[key[0]]] += n
    found = Counter(vehicle_class[vid] for vid, _ in countable & set(tracks_per_pass))
    return {"confusion": {k: dict(v) for k, v in confusion.items()}, "split": dict(split),
            "part": dict(part), "passes": dict(n_passes), "found": dict(found),
            "uncountable": dict(uncountable)}


def _pass_votes(truth: dict[int, list[dict]], pass_of: dict, boxes: Sequence,
                min_iou: float) -> tuple[Counter, Counter]:
    """Per truth pass, how many of a track's boxes follow it, and how many of those cover under half of it."""
    votes: Counter = Counter()
    narrow: Counter = Counter()
    for frame, box in boxes:
        gts = truth.get(frame, [])
        if not gts:
            continue
        ious = iou_matrix(np.array([box]), np.array([g["box"] for g in gts], float))[0]
        cover = [_overlap_fraction(box, g["box"]) for g in gts]
        best = int(np.argmax(ious)) if ious.max() >= min_iou else int(np.argmax(cover))
        if ious[best] >= min_iou or cover[best] >= 0.8:
            key = pass_of[(int(gts[best]["id"]), frame)]
            votes[key] += 1
            g = gts[best]["box"]
            narrow[key] += int((box[2] - box[0]) < 0.5 * (g[2] - g[0]))
    return votes, narrow


def duplicate_check(doc: dict, run: CountRun, min_iou: float = 0.3) -> tuple[int, int]:
    """Tracks the nested-truck rule did not count, and how many of them follow the same truth pass as the
    counted track they lay inside (a true duplicate; the others may have cost a vehicle)."""
    truth = _truth_by_frame(doc)
    pass_of = _pass_of(doc)

    def main_pass(tid: int):
        votes, _ = _pass_votes(truth, pass_of, run.track_boxes.get(tid, []), min_iou)
        return votes.most_common(1)[0][0] if votes else None

    same = sum(1 for tid, holder in (run.duplicates or {}).items()
               if main_pass(tid) is not None and main_pass(tid) == main_pass(holder))
    return len(run.duplicates or {}), same


def track_listing(doc: dict, run: CountRun, truth_class: str, min_iou: float = 0.3) -> list[str]:
    """Markdown table: per truth pass of ``truth_class``, the counted (and nested-rule dropped) tracks on it,
    with their frames and the class they were counted as; plus tracks of that class on other vehicles."""
    truth = _truth_by_frame(doc)
    pass_of = _pass_of(doc)
    vehicle_class = {int(v["id"]): v["class"] for v in [*doc["vehicles"], *doc.get("signs", [])]}
    on_pass: dict = defaultdict(list)
    for tid in [*run.track_class, *(run.duplicates or {})]:
        boxes = run.track_boxes.get(tid, [])
        votes, _ = _pass_votes(truth, pass_of, boxes, min_iou)
        key = votes.most_common(1)[0][0] if votes else None
        counted = run.track_class.get(tid)
        label = counted if counted else f"not counted, inside {run.duplicates[tid]}"
        entry = f"{tid} ({boxes[0][0]}-{boxes[-1][0]}, {len(boxes)} hits, {label})" if boxes else f"{tid} ({label})"
        if key is not None and vehicle_class[key[0]] == truth_class:
            on_pass[key].append((boxes[0][0] if boxes else 0, entry))
        elif counted == truth_class:
            on_pass[("other", key)].append((boxes[0][0] if boxes else 0, entry))
    lines = [f"| truth {truth_class} (vehicle, pass) | tracks: id (frames, matched frames, counted as) |", "|---|---|"]
    for key, entries in sorted(on_pass.items(), key=lambda kv: min(e[0] for e in kv[1])):
        name = f"{key[0]}, {key[1]}" if key[0] != "other" else f"not a {truth_class}: {key[1]}"
        lines.append(f"| {name} | " + "; ".join(e for _, e in sorted(entries)) + " |")
    return lines


def _overlap_fraction(box: Sequence[float], truth: Sequence[float]) -> float:
    """Fraction of ``box``'s area inside ``truth``."""
    ix = max(0.0, min(box[2], truth[2]) - max(box[0], truth[0]))
    iy = max(0.0, min(box[3], truth[3]) - max(box[1], truth[1]))
    area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-9)
    return ix * iy / area


def confusion_markdown(title: str, confusion: dict, columns: Iterable[str]) -> list[str]:
    cols = list(columns)
    lines = [f"| {title} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for row in sorted(confusion):
        lines.append(f"| {row} | " + " | ".join(str(confusion[row].get(c, 0)) for c in cols) + " |")
    return lines


def count_report(seq_dir: Path, dets: dict[int, list[Detection]], classes: Sequence[str] = ("car", "truck"),
                 keyframe_every: int = 10, list_tracks: str | None = None,
                 **counter_args) -> tuple[list[str], dict]:
    """Markdown lines (counts vs truth, detection and track confusion) and the figures behind them."""
    doc = json.loads((seq_dir / "vehicles.json").read_text())
    n_frames = len(list((seq_dir / "image_0").glob("*.png")))
    run = count_sequence(dets, n_frames, classes, keyframe_every, **counter_args)
    truth = truth_totals(doc, n_frames, classes, keyframe_every)
    ground = counter_args.get("ground", SYNTH_GROUND)
    shown = dets if ground is None else {f: relabel_short_trucks(d, ground) for f, d in dets.items()}
    det_conf = detection_confusion(doc, shown)
    trk = track_confusion(doc, run)
    lines = ["| class | counted | truth, per pass | ratio |", "|---|---|---|---|"]
    for cls in classes:
        ratio = run.totals[cls] / truth[cls] if truth[cls] else float("nan")
        lines.append(f"| {cls} | {run.totals[cls]} | {truth[cls]} | {ratio:.2f} |")
    det_cols = [*CACHE_CLASSES, "missed"]
    lines += ["", "Detections (score >= 0.3, IoU >= 0.5, after the height check when it is on) per countable "
              "truth box, per frame:", "",
              *confusion_markdown("truth \\ detected", det_conf["confusion"], det_cols),
              "", "False positives (IoU < 0.3 with every truth box): "
              + ", ".join(f"{c} {n}" for c, n in sorted(det_conf["false_positives"].items())), "",
              "Counted tracks by the truth vehicle they follow (\"none\": no vehicle):", "",
              *confusion_markdown("truth \\ track class", trk["confusion"], classes), "",
              "| truth class | passes (truth, merged within 10 frames in view) | passes with a counted track "
              "| extra tracks on a counted pass "
              "| tracks on part of a vehicle |", "|---|---|---|---|---|"]
    for cls in classes:
        lines.append(f"| {cls} | {trk['passes'].get(cls, 0)} | {trk['found'].get(cls, 0)} | "
                     f"{trk['split'].get(cls, 0)} | {trk['part'].get(cls, 0)} |")
    n_dup, same = duplicate_check(doc, run)
    if n_dup:
        lines += ["", f"Not counted by the nested-truck rule: {n_dup} tracks, {same} of them on the truth pass of "
                  "the counted track they lay inside."]
    if list_tracks:
        lines += ["", f"Counted tracks on each truth {list_tracks} pass (the truth pass a track follows most):", "",
                  *track_listing(doc, run, list_tracks)]
    return lines, {"counts": run.totals, "truth": truth, "detections": det_conf, "tracks": trk}
