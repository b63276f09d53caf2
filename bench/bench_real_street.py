"""The real street end to end: the map's vehicle landmarks against a truth established by eye, and its GeoJSON.

    python bench/bench_real_street.py --graph mopp-demo/graph.json          # score a finished demo
    python bench/bench_real_street.py --run --rate 1                          # run mopp demo, then score it

Inputs: the ``graph.json`` that ``mopp demo --kitti ROOT --sequence r0926 --out DIR`` writes (keyframes
with poses and the landmarks under ``vehicles``), the sequence's ``calib.txt`` (the camera that the
landmarks are projected with) and the truth table ``bench/results/real-street-truth-2026-12-22.csv``
(every distinct vehicle at least 40 px wide and about 30 % visible in 3 or more frames, by side and frame
range, established by looking at the frames).

Scoring, per side of the road: a landmark's *pass frame* is the last frame in which its position
projects inside the left image (the camera poses interpolated between keyframes), the frame in which it
leaves the view, which is how the truth's ``last_frame`` was read off the images. Landmarks and truth
vehicles are paired by the Hungarian method on the pass-frame difference, at most :data:`TOLERANCE`
frames (for those still in view in the last frame, where every one "passes" there, their image columns
in it instead, :func:`pair_cost`). A landmark left over that lies within the tolerance of a paired vehicle
and beside the camera within :data:`LATERAL_TOLERANCE` of that vehicle's landmark is a **double**, one with
no vehicle there is an **extra**, a counted vehicle left over is a **miss**.

The GeoJSON part fits the map's datum from the graph's keyframes and the OXTS packets as the planner does
(services/planner/map/gnss.py, no ``--datum``), exports the map, and reports the distance of every exported
keyframe from the GPS track at its time. With ``--run`` the demo's frames skipped (replay, detector) and
the load are reported too: the camera-rate check.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from mopp.export import map_geojson
from services.planner.map.state import PlannerState
from shared.geodesy import Datum, geodetic_to_enu
from shared.kitti import KittiSequence
from shared.messages import GnssFix, KeyframeEvent
from shared.oxts import read_oxts_folder

RESULTS = Path(__file__).parent / "results"
DATE = "2026-12-22"
TRUTH = RESULTS / f"real-street-truth-{DATE}.csv"
TOLERANCE = 8  # frames (0.8 s, ~6 m at this drive's speed): about the spacing of cars parked nose to tail
PX_PER_FRAME = 20.0  # still in view at the end: 160 px of image column is the tolerance
# A second landmark is a double of a paired vehicle only if it also lies beside the camera where that
# vehicle's landmark does: a car is 1.8 m wide; one 4 m further out is something on the pavement.
LATERAL_TOLERANCE = 2.0
COUNT_TARGET = 0.10


@dataclass(frozen=True)
class TruthVehicle:
    id: str
    side: str
    cls: str
    first: int
    last: int
    counted: bool
    note: str
    u_last: float | None = None  # image column in the last frame, for vehicles still in view at the end


@dataclass(frozen=True)
class Landmark:
    id: int
    cls: str
    side: str
    pass_frame: int
    first_frame: int
    last_frame: int
    u: float = 0.0  # image column at the pass frame
    lateral: float = 0.0  # metres left (-) or right (+) of the camera at the pass frame


def read_truth(path: Path) -> list[TruthVehicle]:
    rows = [line for line in path.read_text().splitlines() if line and not line.startswith("#")]
    return [TruthVehicle(r["id"], r["side"], r["class"], int(r["first_frame"]), int(r["last_frame"]),
                         r["counted"] == "1", r["note"], float(r["u_last"]) if r.get("u_last") else None)
            for r in csv.DictReader(rows)]


def frame_poses(graph: dict, frames: int) -> np.ndarray:
    """(frames, 3, 4) camera-to-world poses: keyframe positions interpolated, the nearer keyframe's rotation."""
    nodes = sorted(graph["nodes"], key=lambda n: n["frame_index"])
    index = np.array([n["frame_index"] for n in nodes], dtype=np.float64)
    poses = np.array([np.reshape(n["pose"], (3, 4)) for n in nodes])
    out = np.empty((frames, 3, 4))
    for f in range(frames):
        out[f, :, 3] = [np.interp(f, index, poses[:, k, 3]) for k in range(3)]
        out[f, :, :3] = poses[int(np.argmin(np.abs(index - f))), :, :3]
    return out


def landmark_pass(position: np.ndarray, poses: np.ndarray, fx: float, cx: float,
                  width: int) -> tuple[int, str, float, float]:
    """The last frame whose image holds the point (pass frame), the side it passes on (L/R), its column and
    its lateral offset (m) there."""
    local = np.einsum("fji,fj->fi", poses[:, :, :3], position[None, :] - poses[:, :, 3])  # R^T (p - c)
    u = fx * local[:, 0] / np.maximum(local[:, 2], 1e-6) + cx
    visible = np.flatnonzero((local[:, 2] > 0.5) & (u >= 0) & (u < width))
    frame = int(visible[-1]) if len(visible) else int(np.argmin(np.linalg.norm(local, axis=1)))
    return frame, "L" if local[frame, 0] < 0 else "R", float(u[frame]), float(local[frame, 0])


def graph_landmarks(graph: dict, poses: np.ndarray, fx: float, cx: float, width: int) -> list[Landmark]:
    out = []
    for v in graph.get("vehicles", []):
        frame, side, u, lateral = landmark_pass(np.asarray(v["position"], dtype=np.float64), poses, fx, cx, width)
        out.append(Landmark(int(v["id"]), str(v["class"]), side, frame, int(v.get("first_frame", -1)),
                            int(v.get("last_frame", -1)), u, lateral))
    return out


def pair_cost(lm: Landmark, t: TruthVehicle, last_frame: int) -> float:
    """Frames between the landmark's pass and the vehicle's; for two still in view at the end, where both
    "pass" at the last frame, their image columns there (:data:`PX_PER_FRAME` px count as a frame)."""
    if lm.pass_frame == t.last == last_frame and t.u_last is not None:
        return abs(lm.u - t.u_last) / PX_PER_FRAME
    return abs(lm.pass_frame - t.last)


def match(landmarks: list[Landmark], truth: list[TruthVehicle], last_frame: int) -> dict:
    """Pairs (landmark -> truth), doubles, extras and misses (see the module docstring)."""
    pairs: dict[int, TruthVehicle] = {}
    for side in ("L", "R"):
        ls = [lm for lm in landmarks if lm.side == side]
        ts = [t for t in truth if t.side == side]
        if not ls or not ts:
            continue
        cost = np.array([[pair_cost(lm, t, last_frame) for t in ts] for lm in ls], dtype=np.float64)
        rows, cols = linear_sum_assignment(np.where(cost <= TOLERANCE, cost, 1e6))
        for r, c in zip(rows, cols):
            if cost[r, c] <= TOLERANCE:
                pairs[ls[r].id] = ts[c]
    doubles, extras = [], []
    paired_at = {t.id: next(x for x in landmarks if x.id == lm_id) for lm_id, t in pairs.items()}
    for lm in landmarks:
        if lm.id in pairs:
            continue
        near = [t for t in truth if t.side == lm.side and pair_cost(lm, t, last_frame) <= TOLERANCE
                and (t.id not in paired_at or abs(paired_at[t.id].lateral - lm.lateral) <= LATERAL_TOLERANCE)]
        if near:
            doubles.append((lm, min(near, key=lambda t: pair_cost(lm, t, last_frame))))
        else:
            extras.append(lm)
    matched = {t.id for t in pairs.values()}
    misses = [t for t in truth if t.counted and t.id not in matched]
    return {"pairs": pairs, "doubles": doubles, "extras": extras, "misses": misses}


def street_georeference(graph: dict, oxts: Path) -> tuple[dict, list[float]]:
    """The planner's fit on this graph and the packets; the GeoJSON keyframes' distances to the GPS track (m)."""
    state = PlannerState()
    nodes = sorted(graph["nodes"], key=lambda n: n["id"])
    for k, node in enumerate(nodes):
        prev = nodes[k - 1]["id"] if k else None
        state.on_keyframe(KeyframeEvent(node["id"], node["frame_index"], node["timestamp"], list(node["pose"]),
                                        prev, nodes[k - 1]["frame_index"] if k else None, 0.0))
    packets = read_oxts_folder(oxts)
    for p in packets:
        state.on_gnss(GnssFix("r0926", p.time, p.latitude, p.longitude, p.altitude, p.accuracy))
    fitted = state.graph.georeference
    if fitted is None:
        return {}, []
    doc = map_geojson({**graph, "georeference": fitted.as_json()}, fitted.datum)
    times = np.array([p.time for p in packets])
    reference = Datum(packets[0].latitude, packets[0].longitude)
    gps = geodetic_to_enu([p.latitude for p in packets], [p.longitude for p in packets], [0.0] * len(packets),
                          reference)
    by_id = {n["id"]: n["timestamp"] for n in nodes}
    distances = []
    for feature in doc["features"]:
        if feature["properties"]["layer"] != "keyframe":
            continue
        lon, lat = feature["geometry"]["coordinates"]
        t = by_id[feature["properties"]["id"]]
        if not times[0] <= t <= times[-1]:
            continue
        e, n, _ = geodetic_to_enu([lat], [lon], [0.0], reference)[0]
        distances.append(float(np.hypot(e - np.interp(t, times, gps[:, 0]), n - np.interp(t, times, gps[:, 1]))))
    return fitted.as_json(), distances


def run_demo(args: argparse.Namespace, out: Path) -> dict:
    """``mopp demo`` on the sequence at ``--rate``; frames skipped by the replay and the detector, and load."""
    command = [sys.executable, "-m", "mopp.cli", "demo", "--kitti", str(args.kitti), "--sequence", args.sequence,
               "--out", str(out), "--rate", str(args.rate), "--timeout", "900"]
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, timeout=1200, check=False)
    if result.returncode != 0:
        sys.exit(f"bench_real_street: mopp demo failed: {result.stderr.strip().splitlines()[-1:]}")
    detector_log = (out / "logs" / "detector.log").read_text()
    processed = sum(int(m) for m in re.findall(r" processed=(\d+)", detector_log))
    skipped = sum(int(m) for m in re.findall(r" skipped=(\d+)", detector_log))
    replay = re.findall(r"replay done frames=(\d+) skipped=(\d+)", result.stderr + result.stdout)
    slam_log = (out / "logs" / "slam.log").read_text()
    return {"load_before": load_before, "load_after": os.getloadavg()[0], "wall_s": time.perf_counter() - started,
            "detector_processed": processed, "detector_skipped": skipped,
            "replay_skipped": int(replay[-1][1]) if replay else None,
            "slam_lost": slam_log.count("tracking lost"), "command": " ".join(command[3:])}


def report(args, graph, landmarks, truth, result, georef, distances, run) -> str:  # noqa: ANN001
    counted = [t for t in truth if t.counted]
    lines = [f"# The real street end to end: landmarks against the truth ({DATE})", "",
             f"Graph: `{args.graph}` ({len(graph['nodes'])} keyframes, {len(landmarks)} landmarks). Truth: "
             f"`{TRUTH.relative_to(RESULTS.parent.parent)}` ({len(counted)} vehicles counted, "
             f"{len(truth) - len(counted)} listed outside the definition). Pairing tolerance {TOLERANCE} frames.", ""]
    if run:
        lines += [f"Run: `mopp {run['command']}`; load {run['load_before']:.2f} before, {run['load_after']:.2f} "
                  f"after ({os.cpu_count()} cores); wall {run['wall_s']:.0f} s; replay frames skipped "
                  f"{run['replay_skipped']}; detector frames processed {run['detector_processed']}, skipped "
                  f"{run['detector_skipped']}; SLAM 'tracking lost' {run['slam_lost']}.", ""]
    classes = sorted({t.cls for t in truth if t.counted} | {lm.cls for lm in landmarks})
    lines += ["| class | truth (counted) | landmarks | paired |", "|---|---|---|---|"]
    for cls in classes:
        paired = sum(1 for t in result["pairs"].values() if t.cls == cls and t.counted)
        lines.append(f"| {cls} | {sum(t.cls == cls for t in counted)} | {sum(lm.cls == cls for lm in landmarks)} "
                     f"| {paired} (truth class) |")
    total_error = (len(landmarks) - len(counted)) / len(counted)
    lines += [f"| all | {len(counted)} | {len(landmarks)} | {sum(t.counted for t in result['pairs'].values())} |",
              "", f"Distinct vehicles: {len(landmarks)} landmarks for {len(counted)} vehicles, "
              f"{100 * total_error:+.1f} % (target within {100 * COUNT_TARGET:.0f} %: "
              f"{'met' if abs(total_error) <= COUNT_TARGET else 'NOT met'}); doubles {len(result['doubles'])} "
              f"(target 0: {'met' if not result['doubles'] else 'NOT met'}); misses {len(result['misses'])}; "
              f"extras {len(result['extras'])}.", "",
              "Pairs (landmark -> vehicle, pass frame vs truth last frame):", ""]
    for lm_id, t in sorted(result["pairs"].items(), key=lambda kv: (kv[1].side, kv[1].last)):
        lm = next(lm for lm in landmarks if lm.id == lm_id)
        flag = "" if t.counted else f" (not counted: {t.note})"
        lines.append(f"- {lm.cls} #{lm.id} -> {t.id} {t.cls} ({lm.pass_frame} vs {t.last}){flag}")
    lines += ["", "Misses (counted vehicles no landmark stands for):", ""]
    lines += [f"- {t.id} {t.cls}, {t.side}, frames {t.first}-{t.last}: {t.note}"
              for t in result["misses"]] or ["- none"]
    lines += ["", "Doubles (a second landmark on a paired vehicle):", ""]
    lines += [f"- {lm.cls} #{lm.id} passes at {lm.pass_frame} (seen {lm.first_frame}-{lm.last_frame}, "
              f"{lm.lateral:+.1f} m beside the camera), beside {t.id}" for lm, t in result["doubles"]] or ["- none"]
    lines += ["", "Extras (no vehicle of the truth within the tolerance):", ""]
    lines += [f"- {lm.cls} #{lm.id} {lm.side} passes at {lm.pass_frame} (seen {lm.first_frame}-{lm.last_frame}, "
              f"column {lm.u:.0f} px, {lm.lateral:+.1f} m beside the camera there)"
              for lm in result["extras"]] or ["- none"]
    if georef:
        d = np.array(distances)
        lines += ["", "## GeoJSON without --datum", "",
                  f"Datum fitted from the graph's keyframes and the {georef['pairs']} OXTS pairs: lat "
                  f"{georef['latitude']:.7f}, lon {georef['longitude']:.7f}, heading {georef['heading']:.2f} deg, "
                  f"fit RMS {georef['rms_m']:.3f} m (max {georef['max_m']:.3f} m). Exported keyframes against the "
                  f"GPS track at their time (OXTS unit, not moved to the camera): median {np.median(d):.3f} m, "
                  f"max {d.max():.3f} m over {len(d)} keyframes."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    shared = Path(os.environ.get("MOPP_SHARED", Path(__file__).resolve().parents[1] / ".." / "shared"))
    parser.add_argument("--graph", type=Path, help="graph.json of a finished mopp demo")
    parser.add_argument("--run", action="store_true", help="run mopp demo first (at --rate) and score its graph")
    parser.add_argument("--rate", type=float, default=1.0, help="with --run: replay speed (1 = camera rate)")
    parser.add_argument("--kitti", type=Path, default=shared / "data" / "kitti-raw-0926")
    parser.add_argument("--sequence", default="r0926")
    parser.add_argument("--truth", type=Path, default=TRUTH)
    parser.add_argument("--out", type=Path, help="markdown report (default: print only)")
    args = parser.parse_args(argv)
    run = None
    if args.run:
        folder = Path(tempfile.mkdtemp(prefix="mopp-real-street-"))
        run = run_demo(args, folder)
        args.graph = folder / "graph.json"
    if args.graph is None:
        parser.error("give --graph FILE or --run")
    graph = json.loads(args.graph.read_text())
    seq = KittiSequence.open(args.kitti, args.sequence)
    camera = seq.calibration
    poses = frame_poses(graph, len(seq))
    landmarks = graph_landmarks(graph, poses, camera.fx, camera.cx, camera.width)
    truth = read_truth(args.truth)
    result = match(landmarks, truth, len(seq) - 1)
    georef, distances = street_georeference(graph, args.kitti / "oxts")
    text = report(args, graph, landmarks, truth, result, georef, distances, run)
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
