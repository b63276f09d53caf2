"""Benchmark: the place map on a synthetic drive against its ground truth, and plans on it over Zenoh.

Input: a synthetic KITTI-layout drive (``mopp synth``) and the planner state of a whole-pipeline run over it
(``mopp demo --kitti ROOT --sequence NN`` with ``MOPP_STATE_DIR``); without ``--state`` the benchmark makes
that run itself (camera rate, all four services, minutes on a long drive).

Measured:

1. sizes: keyframes, places, place edges, segments, landmarks; the place layer's full build and the
   incremental cost per keyframe;
2. objects counted by the map against the truth (distinct vehicles, and per pass), per class, for the place
   layer and the keyframe layer; landmark position errors (ground plane, to the nearest true vehicle);
3. Pareto-set sizes on ``--queries`` random keyframe pairs, place layer against keyframe layer, and the place
   layer's answers against the true street network with true counts (mopp/map_truth.py);
4. over a real router and planner (restarted on a copy of the state): plan round trips one at a time, p50 and
   p99 per layer, and ``--concurrent`` plans sent at once on the place layer (all answered? wall time).

Usage::

    .venv/bin/python -m bench.bench_places --synth /data/synth00 --sequence 00 [--state DIR] [--label 00]

Writes ``bench/results/places-<label>-<date>.{json,md,png}`` and prints the tables.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mopp.demo import choose_query, free_endpoint
from mopp.map_truth import (
    distinct_truth,
    fused_truth_matches,
    landmark_errors,
    map_totals,
    per_pass_truth,
    true_street_graph,
    true_streets,
)
from mopp.plot import draw_plan
from mopp.supervisor import Supervisor
from services.planner.map.place_layer import PlaceLayer
from services.planner.map.state import PlannerState
from services.planner.requests import parse_plan_request, run_plan
from services.planner.search.costgraph import CostGraph
from services.planner.search.pareto import pareto_paths
from shared import keys
from shared.bus import Bus
from shared.config import BusConfig
from shared.log import setup_logging
from shared.store import MessageStore

REPO_ROOT = Path(__file__).resolve().parents[1]
CLASSES = ("car", "truck")


def aligned_to_truth(graph, graph_json: dict, synth: Path, sequence: str) -> tuple[dict, Callable]:
    """SLAM's map moved onto the true poses: SE(3) Umeyama over the keyframes (as the SLAM benchmarks align).

    Returns a copy of ``graph_json`` with the landmarks moved, and the function that moves a position."""
    from services.slam.evaluation import umeyama_alignment

    truth = np.loadtxt(synth / "poses" / f"{sequence}.txt").reshape(-1, 3, 4)
    kfs = [kf for kf in graph.keyframes.values() if kf.frame_index < len(truth)]
    source = np.array([kf.position for kf in kfs])
    target = np.array([truth[kf.frame_index][:, 3] for kf in kfs])
    rotation, translation, _ = umeyama_alignment(source, target)

    def move(position) -> list[float]:
        return (rotation @ np.asarray(position, float) + translation).tolist()

    moved = dict(graph_json)
    moved["vehicles"] = [{**v, "position": move(v["position"])} for v in graph_json["vehicles"]]
    return moved, move


def run_pipeline(synth: Path, sequence: str, state: Path, out: Path) -> None:
    """The whole pipeline over the drive at camera rate (mopp demo), keeping the planner's state."""
    env = dict(os.environ, MOPP_STATE_DIR=str(state))
    cmd = [sys.executable, "-m", "mopp.cli", "demo", "--kitti", str(synth), "--sequence", sequence,
           "--out", str(out), "--timeout", "900"]
    print("running:", " ".join(cmd), flush=True)
    subprocess.run(cmd, env=env, check=True)


def detect_offline(graph, synth: Path, sequence: str, cache: Path) -> int:
    """Replace the map's counts by a detector pass over *every* frame (the live run may have skipped some
    when the machine was loaded), with SLAM's keyframes as edge boundaries; cached in ``cache`` (JSON)."""
    if cache.is_file():
        counts = json.loads(cache.read_text())
    else:
        from tqdm import tqdm

        from services.detector.counting import EdgeCounter
        from services.detector.detect import Detector
        from services.detector.pipeline import CountingPipeline
        from services.detector.sightings import locate
        from services.detector.state import LOW_SCORE
        from shared.kitti import KittiSequence

        seq = KittiSequence.open(synth, sequence)
        camera = seq.calibration
        detector = Detector(score_threshold=LOW_SCORE, classes=CLASSES, threads=1)
        pipeline = CountingPipeline(EdgeCounter(classes=CLASSES, score_threshold=0.3, low_score_threshold=LOW_SCORE))
        closed = []
        prev_of = {b: a for a, b in graph.odometry}
        for kf in sorted(graph.keyframes.values(), key=lambda k: k.frame_index):
            prev = prev_of.get(kf.id)
            if prev is not None:
                closed += pipeline.add_keyframe(prev, kf.id, kf.frame_index, graph.keyframes[prev].frame_index)
        for i in tqdm(range(len(seq)), desc="detector, every frame", unit="frame"):
            left, right = seq.read(i)
            closed += pipeline.add_frame(i, locate(detector.detect(left), left, right, camera))
        closed += pipeline.end_of_sequence(len(seq) - 1)
        counts = [{"a": c.a, "b": c.b, "counts": c.counts,
                   "sightings": [s.as_wire().to_wire() for s in c.sightings]} for c in closed]
        if pipeline.orphan_sightings and counts:
            counts[-1]["sightings"] += [s.as_wire().to_wire() for s in pipeline.orphan_sightings]
        cache.write_text(json.dumps(counts))
    from services.planner.map.graph import Counts
    from shared.messages import Sighting

    for item in counts:
        sightings = tuple(Sighting.from_wire(s) for s in item["sightings"])
        graph.set_counts(item["a"], item["b"], Counts(item["counts"], 10**6, sightings=sightings))
    return len(counts)


def load_map(state: Path) -> PlannerState:
    planner = PlannerState(store=MessageStore(state / "planner.sqlite"))
    done = planner.recover()
    print(f"recovered {done.applied} stored messages ({done.bad} unreadable) from {state}")
    planner.store = None  # read only from here on
    return planner


def time_place_layer(graph) -> dict:
    """Full build (median of 3) and the cost of adding keyframes one at a time (same poses)."""
    builds = []
    for _ in range(3):
        layer = PlaceLayer()
        started = time.perf_counter()
        layer.view(graph)
        builds.append(time.perf_counter() - started)
    layer = PlaceLayer()
    ids = sorted(graph.keyframes)
    prev_of = {b: a for a, b in graph.odometry}
    from services.planner.map.places import heading_of

    started = time.perf_counter()
    for kf_id in ids:
        kf = graph.keyframes[kf_id]
        layer.places.add_keyframe(kf_id, (kf.position[0], kf.position[2]), heading_of(kf.pose), prev_of.get(kf_id))
    per_keyframe = (time.perf_counter() - started) / max(1, len(ids))
    return {"full_build_ms": 1000 * statistics.median(builds), "add_keyframe_us": 1e6 * per_keyframe}


def random_pairs(ids: list[int], n: int, seed: int = 0) -> list[tuple[int, int]]:
    rng = np.random.default_rng(seed)
    pairs = []
    while len(pairs) < n:
        a, b = (int(v) for v in rng.choice(ids, 2, replace=False))
        pairs.append((a, b))
    return pairs


def pareto_sizes(graph, pairs) -> dict:
    out = {"places": [], "keyframes": []}
    for a, b in pairs:
        for layer in out:
            plan = run_plan(graph, parse_plan_request({"start": str(a), "goal": str(b), "layer": layer}, graph))
            out[layer].append(len(plan["paths"]))
    return out


def against_true_network(graph, move, synth_seq: Path, vehicles: dict, pairs) -> list[dict]:
    """Per query: Pareto size, shortest distance and fewest cars on the learned place graph and on the truth."""
    streets = true_streets(synth_seq)
    triples, positions = true_street_graph(streets, vehicles, CLASSES)
    truth = CostGraph.from_edges(triples, 1 + len(CLASSES), directed=False, nodes=sorted(positions))
    ids = sorted(positions)
    pts = np.array([positions[i] for i in ids])
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    rows = []
    for a, b in pairs:
        plan = run_plan(graph, parse_plan_request({"start": str(a), "goal": str(b)}, graph))
        pa, pb = move(graph.keyframes[a].position), move(graph.keyframes[b].position)
        ta, tb = (ids[int(tree.query((p[0], p[2]))[1])] for p in (pa, pb))
        if ta == tb:
            continue
        result = pareto_paths(truth, ta, tb)
        if not result.paths or not plan["paths"]:
            continue
        learned = [p["cost"] for p in plan["paths"]]
        true = [p.cost for p in result.paths]
        rows.append({"start": a, "goal": b, "learned_paths": len(learned), "true_paths": len(true),
                     "shortest_ratio": min(c[0] for c in learned) / max(1e-9, min(c[0] for c in true)),
                     "fewest_cars_learned": min(c[1] for c in learned), "fewest_cars_true": min(c[1] for c in true),
                     "fewest_vehicles_learned": min(c[1] + c[2] for c in learned),
                     "fewest_vehicles_true": min(c[1] + c[2] for c in true)})
    return rows


async def live_latencies(state: Path, pairs, concurrent: int, log) -> dict:
    """Round trips through a real router and planner restarted on a copy of the state."""
    copy = Path(tempfile.mkdtemp(prefix="mopp-bench-places-"))
    shutil.copy(state / "planner.sqlite", copy / "planner.sqlite")
    endpoint = free_endpoint()
    env = dict(os.environ, MOPP_ZENOH_CONNECT=endpoint, MOPP_STATE_DIR=str(copy))
    supervisor = Supervisor.for_services(["router", "planner"], endpoint, log, env=env, restart=False,
                                         log_dir=str(copy / "logs"))
    supervisor.start_all()
    out: dict = {}
    try:
        alive = await supervisor.wait_alive(120.0)
        if len(alive) < 2:
            raise SystemExit(f"bench: services did not come up ({sorted(alive)}); logs in {copy / 'logs'}")
        bus = await Bus.open(BusConfig(connect=[endpoint]))
        try:
            for layer in ("places", "keyframes"):
                times, sizes = [], []
                for a, b in pairs:
                    started = time.perf_counter()
                    (reply,) = await bus.get(f"{keys.PLAN}?start={a};goal={b};layer={layer}", timeout=120.0)
                    times.append(time.perf_counter() - started)
                    sizes.append(len(reply.json()["paths"]))
                out[layer] = {"p50_ms": 1000 * float(np.percentile(times, 50)),
                              "p99_ms": 1000 * float(np.percentile(times, 99)), "mean_paths": float(np.mean(sizes))}
            burst = random_pairs(sorted({p for pair in pairs for p in pair}), concurrent, seed=1)
            started = time.perf_counter()

            async def one(a: int, b: int) -> tuple[bool, float]:
                t0 = time.perf_counter()
                replies = await bus.get(f"{keys.PLAN}?start={a};goal={b}", timeout=120.0)
                return bool(replies and replies[0].ok), time.perf_counter() - t0

            results = await asyncio.gather(*(one(a, b) for a, b in burst))
            wall = time.perf_counter() - started
            per = [t for _, t in results]
            out["concurrent"] = {"queries": concurrent, "answered": sum(ok for ok, _ in results), "wall_s": wall,
                                 "p50_ms": 1000 * float(np.percentile(per, 50)),
                                 "p99_ms": 1000 * float(np.percentile(per, 99))}
        finally:
            bus.close()
    finally:
        supervisor.stop_all()
        shutil.rmtree(copy, ignore_errors=True)
    return out


def markdown(report: dict) -> str:
    s, c = report["sizes"], report["counts"]
    lines = [f"# Place map on synthetic drive {report['label']} ({report['date']}, {report['machine']})", "",
             f"Command: `{report['command']}`", "",
             "| | keyframes | places | place edges | segments | landmarks | full build | per keyframe |",
             "|---|---|---|---|---|---|---|---|",
             f"| | {s['keyframes']} | {s['places']} | {s['place_edges']} | {s['segments']} | {s['landmarks']} | "
             f"{report['timing']['full_build_ms']:.0f} ms | {report['timing']['add_keyframe_us']:.0f} µs |", "",
             "| class | place map | truth, distinct | error | keyframe map | truth, per pass |",
             "|---|---|---|---|---|---|"]
    for cls in CLASSES:
        want = c["distinct"][cls]
        got = c["places"][cls]
        err = f"{100 * (got - want) / want:+.1f} %" if want else "-"
        lines.append(f"| {cls} | {got} | {want} | {err} | {c['keyframes'][cls]} | {c['per_pass'][cls]} |")
    e = report["landmark_error_m"]
    lines += ["", f"Landmark position error (SLAM map aligned to the true poses, SE(3); ground plane, to the "
              f"nearest true vehicle of its class): median "
              f"{e['median']:.2f} m, p90 {e['p90']:.2f} m; {report['matches']}", ""]
    p = report["pareto_sizes"]
    lines += [f"Pareto-set size over {len(p['places'])} random keyframe pairs: place layer median "
              f"{statistics.median(p['places'])}, mean {np.mean(p['places']):.1f}, max {max(p['places'])}; keyframe "
              f"layer median {statistics.median(p['keyframes'])}, mean {np.mean(p['keyframes']):.1f}, "
              f"max {max(p['keyframes'])}.", ""]
    t = report["against_truth"]
    if t:
        lines += [f"Against the true street network with true counts ({len(t)} queries): learned/true shortest "
                  f"distance median {statistics.median(r['shortest_ratio'] for r in t):.3f}; Pareto size learned "
                  f"median {statistics.median(r['learned_paths'] for r in t)}, true median "
                  f"{statistics.median(r['true_paths'] for r in t)}; fewest vehicles on a route: learned - true "
                  f"median {statistics.median(r['fewest_vehicles_learned'] - r['fewest_vehicles_true'] for r in t)}.",
                  ""]
    live = report.get("live")
    if live:
        lines += ["| plans over Zenoh | p50 | p99 | mean Pareto size |", "|---|---|---|---|"]
        for layer in ("places", "keyframes"):
            row = live[layer]
            lines.append(f"| {layer}, one at a time | {row['p50_ms']:.1f} ms | {row['p99_ms']:.1f} ms | "
                         f"{row['mean_paths']:.1f} |")
        cc = live["concurrent"]
        lines += ["", f"{cc['queries']} concurrent plans (place layer): {cc['answered']} answered in "
                  f"{cc['wall_s']:.2f} s (p50 {cc['p50_ms']:.0f} ms, p99 {cc['p99_ms']:.0f} ms per query)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--synth", required=True, type=Path, help="synthetic KITTI-layout root")
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--state", type=Path, help="planner state of a finished run (default: run one now)")
    parser.add_argument("--label", help="name in the result files (default: the sequence)")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--concurrent", type=int, default=200)
    parser.add_argument("--no-live", action="store_true", help="skip the round trips over Zenoh")
    parser.add_argument("--detect-offline", type=Path, metavar="CACHE.json",
                        help="recount with the detector on every frame (no frame skipped), cached in CACHE.json")
    parser.add_argument("--results", type=Path, default=REPO_ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    label = args.label or args.sequence
    seq_dir = args.synth / "sequences" / args.sequence
    state = args.state
    if state is None:
        state = Path(tempfile.mkdtemp(prefix="mopp-places-state-"))
        run_pipeline(args.synth, args.sequence, state, state / "demo")
    planner = load_map(state)
    graph = planner.graph
    if args.detect_offline:
        print(f"recounted {detect_offline(graph, args.synth, args.sequence, args.detect_offline)} edges offline")
        label += "-every-frame"
    graph_json = graph.to_json()
    vehicles = json.loads((seq_dir / "vehicles.json").read_text())
    aligned, move = aligned_to_truth(graph, graph_json, args.synth, args.sequence)
    errors = landmark_errors(aligned, vehicles)
    pairs = random_pairs(sorted(graph.keyframes), args.queries)
    report = {
        "label": label, "date": dt.date.today().isoformat(), "machine": f"{os.cpu_count()} cores",
        "command": "python -m bench.bench_places " + " ".join(argv if argv is not None else sys.argv[1:]),
        "sizes": {"keyframes": len(graph.keyframes), **graph.places.size(graph),
                  "place_edges": len(graph_json["places"]["edges"])},
        "timing": time_place_layer(graph),
        "counts": {"places": map_totals(graph_json["places"], CLASSES), "keyframes": map_totals(graph_json, CLASSES),
                   "distinct": distinct_truth(vehicles, CLASSES), "per_pass": per_pass_truth(vehicles, CLASSES),
                   "landmarks": {c: sum(1 for v in graph_json["vehicles"] if v["class"] == c) for c in CLASSES},
                   "moving": graph_json["places"]["moving_objects"],
                   "unlocated": graph_json["places"]["unlocated_objects"]},
        "landmark_error_m": {"median": float(np.median(errors)) if errors else float("nan"),
                             "p90": float(np.percentile(errors, 90)) if errors else float("nan")},
        "matches": fused_truth_matches(aligned, vehicles),
        "pareto_sizes": pareto_sizes(graph, pairs),
        "against_truth": against_true_network(graph, move, seq_dir, vehicles, pairs),
    }
    start, goal = choose_query(graph_json)
    plan = run_plan(graph, parse_plan_request({"start": str(start), "goal": str(goal)}, graph))
    by_passes = run_plan(graph, parse_plan_request({"start": str(start), "goal": str(goal), "layer": "keyframes"},
                                                    graph))
    report["demo_query"] = {"start": start, "goal": goal, "places_paths": len(plan["paths"]),
                            "keyframes_paths": len(by_passes["paths"])}
    if not args.no_live:
        report["live"] = asyncio.run(live_latencies(state, pairs, args.concurrent, setup_logging("bench")))
    args.results.mkdir(parents=True, exist_ok=True)
    stem = args.results / f"places-{label}-{report['date']}"
    stem.with_suffix(".json").write_text(json.dumps(report, indent=1))
    stem.with_suffix(".md").write_text(markdown(report))
    draw_plan(graph_json, plan, stem.with_suffix(".png"))
    draw_plan(graph_json, by_passes, args.results / f"places-{label}-{report['date']}-keyframe-layer.png")
    print(markdown(report))
    print(f"demo query {start} -> {goal}: {len(plan['paths'])} Pareto paths on places, "
          f"{len(by_passes['paths'])} on keyframes")
    print(f"written {stem}.{{json,md,png}}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
