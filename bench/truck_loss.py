"""Where the synthetic town's trucks are lost between the detector and the map's landmarks (issue 25).

    python -m bench.truck_loss --sequence DIR/sequences/00 --cache /tmp/dets.jsonl [--poses DIR/poses/00.txt]

Offline over the cache of ``bench.truck_cache`` (the service's detections with stereo points): the service's
counter (:class:`EdgeCounter`, keyframes every ``--keyframe-every`` frames in place of SLAM's), its sightings,
placed with the true poses and fused into landmarks by the planner's rules (``landmarks.py``). Each true truck
the drive recognises (``map_truth.distinct_truth``) is then followed through the stages; the first stage it
does not pass is where it was lost. Prints the breakdown and the distinct counts per class.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from bench.truck_cache import read_cache
from mopp.map_truth import _recognised, distinct_truth
from services.detector.box_tracking import iou_matrix
from services.detector.counting import EdgeCounter, GroundPlane
from services.planner.map.landmarks import (
    LandmarkSettings,
    PoseTrack,
    SightingRecord,
    build_landmarks,
    place_sightings,
    transient_counts,
)

HORIZON, CAMERA_HEIGHT, ROWS = 185.2157, 1.65, 376
MATCH_IOU = 0.3


def run_counter(dets: dict, n_frames: int, keyframe_every: int, **counter_args):
    """The counter over every frame: counted tracks, sightings, and per track its matched detections."""
    counter = EdgeCounter(ground=GroundPlane(HORIZON, CAMERA_HEIGHT, ROWS), **counter_args)
    sightings, edge_counts = [], {}
    matched: dict[int, list] = defaultdict(list)
    confirmed: set[int] = set()
    for frame in range(n_frames):
        counter.add_frame(frame, dets.get(frame, []))
        for track in counter.tracker.tracks:
            if track.last_frame == frame:
                matched[track.track_id].append((frame, track.last_detection))
            if track.confirmed:
                confirmed.add(track.track_id)
        if (frame + 1) % keyframe_every == 0 or frame == n_frames - 1:
            k = frame // keyframe_every
            tally = counter.close_edge(k, k + 1, frame)
            sightings += tally.sightings
            edge_counts[(k, k + 1)] = tally.counts
    # The service sends the tracks alive at the end with the last edge (pipeline.end_of_sequence).
    sightings += counter.finish_sightings()
    return counter, sightings, matched, confirmed, edge_counts


def truth_followers(doc: dict, matched: dict) -> dict[int, Counter]:
    """Truth vehicle id -> Counter(track id -> frames on which the track's box follows it, IoU >= 0.3)."""
    truth = {int(f): boxes for f, boxes in doc["frames"].items()}
    by_frame: dict[int, list] = defaultdict(list)
    for tid, hits in matched.items():
        for frame, det in hits:
            by_frame[frame].append((tid, det.box))
    out: dict[int, Counter] = defaultdict(Counter)
    for frame, items in by_frame.items():
        gts = [g for g in truth.get(frame, []) if g["class"] in ("car", "truck")]
        if not gts:
            continue
        ious = iou_matrix(np.array([b for _, b in items], float), np.array([g["box"] for g in gts], float))
        for k, (tid, _) in enumerate(items):
            j = int(np.argmax(ious[k]))
            if ious[k, j] >= MATCH_IOU:
                out[int(gts[j]["id"])][tid] += 1
    return out


def raw_best(doc: dict, dets: dict, vid: int) -> tuple[float, float]:
    """Best truck score and best any-class score of detections on vehicle ``vid`` (IoU >= 0.4), any frame."""
    best_truck = best_any = 0.0
    for frame, boxes in doc["frames"].items():
        for g in boxes:
            if int(g["id"]) != vid:
                continue
            found = dets.get(int(frame), [])
            if not found:
                continue
            ious = iou_matrix(np.array([g["box"]], float), np.array([d.box for d in found], float))[0]
            for d, v in zip(found, ious):
                if v >= 0.4:
                    best_any = max(best_any, d.score)
                    if d.cls == "truck":
                        best_truck = max(best_truck, d.score)
    return best_truck, best_any


def analyse(seq: Path, cache: Path, poses_file: Path, keyframe_every: int, verbose: bool, vote=None,
            **counter_args) -> dict:
    vote = vote or (lambda s, hits: s.cls)
    doc = json.loads((seq / "vehicles.json").read_text())
    dets = read_cache(cache)
    n_frames = max(dets) + 1
    counter, sightings, matched, confirmed, edge_counts = run_counter(dets, n_frames, keyframe_every, **counter_args)
    poses = np.loadtxt(poses_file).reshape(-1, 3, 4)
    track = PoseTrack((f, poses[f].ravel()) for f in range(0, n_frames, keyframe_every))
    records = [SightingRecord(s.track, vote(s, matched[s.track]), s.a, s.b, s.points) for s in sightings]
    settings = LandmarkSettings()
    placed = place_sightings(records, track, settings)
    landmarks = build_landmarks(placed, settings)
    lm_of = {t: lm for lm in landmarks for t in lm.tracks}
    placed_of = {p.record.track: p for p in placed}
    cls_of = {int(v["id"]): v["class"] for v in doc["vehicles"]}
    followers = truth_followers(doc, matched)
    owner = {}  # track id -> the truth vehicle it follows most
    for vid, tracks in followers.items():
        for tid, n in tracks.items():
            if tid not in owner or n > followers[owner[tid]][tid]:
                owner[tid] = vid
    stages: Counter = Counter()
    lines = []
    for vid in sorted(v for v in _recognised(doc) if cls_of.get(v) == "truck"):
        mine = [t for t, n in followers.get(vid, {}).items() if owner.get(t) == vid]
        counted = {t: counter.counted_tracks[t] for t in mine if t in counter.counted_tracks}
        lms = {lm_of[t].id: lm_of[t] for t in counted if t in lm_of}
        truck_lms = [lm for lm in lms.values() if lm.cls == "truck"]
        transient_truck = [t for t, c in counted.items() if c == "truck" and t not in lm_of]
        if truck_lms:
            shared = [lm for lm in truck_lms
                      if any(owner.get(t) not in (vid, None) and cls_of.get(owner.get(t)) == "truck"
                             for t in lm.tracks)]
            stage = "landmark truck, fused with another truck" if shared else "ok: landmark truck"
        elif transient_truck:
            stage = "ok: counted truck, not a landmark (moving/unlocated)"
        elif not followers.get(vid):
            best_truck, best_any = raw_best(doc, dets, vid)
            stage = "never detected (>=0.3)" if best_any < 0.3 else "detected, no track follows it"
        elif not counted:
            stage = "tracked, never counted" if not any(t in confirmed for t in mine) else \
                "confirmed, never counted (wide hits / nested)"
        elif all(c == "car" for c in counted.values()):
            stage = "counted as car"
        else:
            stage = "counted truck, landmark voted car"
        stages[stage] += 1
        if verbose:
            detail = "; ".join(
                f"t{t}({matched[t][0][0]}-{matched[t][-1][0]}, {len(matched[t])} hits, "
                f"{counter.counted_tracks.get(t, 'uncounted')}, "
                f"votes {dict((k, v[0]) for k, v in _votes(matched[t]).items())}, "
                f"max truck {max((d.score for _, d in matched[t] if d.cls == 'truck'), default=0):.2f}, "
                f"lm {lm_of[t].id if t in lm_of else '-'}"
                f"{'/' + lm_of[t].cls + ' ' + str([owner.get(x) for x in lm_of[t].tracks]) if t in lm_of else ''}"
                f"{' moving' if t in placed_of and placed_of[t].moving else ''}"
                f"{' nopos' if t in placed_of and placed_of[t].position is None else ''})"
                for t in sorted(mine, key=lambda t: matched[t][0][0]) if len(matched[t]) >= 2)
            lines.append(f"truck {vid}: {stage} | {detail}")
    # Truck landmarks on no true truck (a car or two fused, or nothing): what offsets the lost ones.
    false_trucks = [lm for lm in landmarks if lm.cls == "truck"
                    and not any(cls_of.get(owner.get(t)) == "truck" for t in lm.tracks)]
    for lm in false_trucks:
        lines.append(f"false truck landmark {lm.id}: tracks {lm.tracks} on vehicles "
                     f"{[(owner.get(t), cls_of.get(owner.get(t))) for t in lm.tracks]}")
    stages["(truck landmarks on no true truck)"] = len(false_trucks)
    totals = Counter(lm.cls for lm in landmarks)
    transients: Counter = Counter()
    for left in transient_counts(edge_counts, placed, ("car", "truck")).values():
        transients.update(left)
    return {"stages": stages, "lines": lines, "landmarks": dict(totals), "transients": dict(transients),
            "truth": distinct_truth(doc), "counted_tracks": Counter(counter.counted_tracks.values())}


def _votes(hits) -> dict:
    out: dict = {}
    for _, d in hits:
        out.setdefault(d.cls, [0, 0.0])
        out[d.cls][0] += 1
        out[d.cls][1] += d.score
    return out


def _nb(hits, min_width=0.0):
    from services.detector.box_tracking import VEHICLE_CONFUSION, track_class
    votes = _votes([(f, d) for f, d in hits if d.box[2] - d.box[0] >= min_width])
    return track_class(votes, VEHICLE_CONFUSION) if votes else None


def _weighted(hits):
    votes = _votes(hits)
    return max(votes, key=lambda c: votes[c][1])


VOTES = {
    "service": lambda s, hits: s.cls,  # the sighting's class as the detector service sends it
    "final": lambda s, hits: _nb(hits) or s.cls,
    "wide40": lambda s, hits: _nb(hits, 40.0) or s.cls,
    "wide60": lambda s, hits: _nb(hits, 60.0) or s.cls,
    "score": lambda s, hits: _weighted(hits),
    "score-wide40": lambda s, hits: _weighted([h for h in hits if h[1].box[2] - h[1].box[0] >= 40]) if any(
        h[1].box[2] - h[1].box[0] >= 40 for h in hits) else s.cls,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--poses", type=Path, default=None, help="true poses (default: ../../poses/NN.txt)")
    parser.add_argument("--keyframe-every", type=int, default=4)
    parser.add_argument("-v", "--verbose", action="store_true")
    parser.add_argument("--vote", default="service", choices=sorted(VOTES))
    args = parser.parse_args(argv)
    poses = args.poses or args.sequence.parents[1] / "poses" / f"{args.sequence.name}.txt"
    out = analyse(args.sequence, args.cache, poses, args.keyframe_every, args.verbose, VOTES[args.vote])
    for line in out["lines"]:
        print(line)
    print("| where the true truck ends | trucks |\n|---|---|")
    for stage, n in out["stages"].most_common():
        print(f"| {stage} | {n} |")
    print("landmarks", out["landmarks"], "transient", out["transients"], "truth", out["truth"],
          "counted tracks", dict(out["counted_tracks"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
