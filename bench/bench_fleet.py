"""The fleet's merged map against one vehicle driving it all, and against the truth.

Renders (or reuses) the synthetic town along a drive (``--poses``, e.g. KITTI 00's ground truth; default: the
built-in route), then runs it twice on real processes over one router, at the same replay ``--rate``:

1. **fleet**: the drive split into ``--vehicles`` overlapping parts (mopp/fleet_demo.py ``split_drive``), one
   SLAM + detector per vehicle in ``mopp/carK``, all at once, merged by the fleet service into ``mopp/fleet``;
2. **single**: the whole drive by one vehicle, through the same fleet service (its merged map is its own).

Reports, from each run's ``mopp/fleet`` planner map: keyframe ATE (one SE(3) alignment for the whole map, on
the ground plane: both trajectories flattened, y = 0), the fleet's against the single run's (target <= 1.2x);
distinct landmarks per class against the town's truth (target within 10 %); shared streets as one chain of
places: of the keyframes that stand (truly) within ``--shared-radius`` of another vehicle's keyframe, the share
on one chain of places with that vehicle (target: all; ``shared_streets`` says why), and the share whose place
holds a keyframe of another vehicle too; the fleet's counters; the SLAMs' dropped
frames (the rate these cores hold). Writes bench/results/fleet-<label>-2026-12-22.md and a picture of the merged
map coloured by vehicle.

    .venv/bin/python -m bench.bench_fleet [--poses FILE] [--vehicles 3] [--rate 0.3] [--label default]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mopp.fleet_demo import FRAME_STRIDE, FleetRun, fleet_run, split_drive, true_track
from mopp.synth import cli as synth_cli
from shared.keyframe_id import label_of

REPO = Path(__file__).resolve().parents[1]
DATE = "2026-12-22"


def render(args: argparse.Namespace) -> tuple[Path, int]:
    root = Path(args.root) / (f"synth-seed{args.seed}" + (f"-{Path(args.poses).stem}" if args.poses else "")
                              + (f"-{args.frames}" if args.frames else ""))
    argv = ["--out", str(root), "--seed", str(args.seed), "--quiet"]
    argv += ["--poses", args.poses] if args.poses else []
    argv += ["--frames", str(args.frames)] if args.frames else []
    if synth_cli.main(argv) != 0:
        raise SystemExit("bench_fleet: rendering failed")
    frames = len(list((root / "sequences" / "00" / "image_0").glob("*.png")))
    return root, frames


def flat(positions: np.ndarray) -> np.ndarray:
    out = np.array(positions, float)
    out[:, 1] = 0.0
    return out


def keyframe_ate(graph: dict, truth: np.ndarray) -> tuple[float, dict[str, float]]:
    """RMSE (m) of the keyframes after one rigid alignment on the ground plane, and per vehicle label."""
    from services.slam.evaluation import absolute_trajectory_error

    nodes = [n for n in graph["nodes"] if n["frame_index"] % FRAME_STRIDE < len(truth)]
    est = np.tile(np.eye(4), (len(nodes), 1, 1))
    gt = np.tile(np.eye(4), (len(nodes), 1, 1))
    est[:, :3, 3] = flat([n["position"] for n in nodes])
    gt[:, :3, 3] = flat([truth[n["frame_index"] % FRAME_STRIDE][:3, 3] for n in nodes])
    ate = absolute_trajectory_error(est, gt)
    aligned = est[:, :3, 3] @ np.asarray(ate.rotation).T * ate.scale + np.asarray(ate.translation)
    error = np.linalg.norm(aligned - gt[:, :3, 3], axis=1)
    labels = np.array([str(label_of(n["id"])) for n in nodes])
    return ate.rmse, {lb: float(np.sqrt((error[labels == lb] ** 2).mean())) for lb in sorted(set(labels))}


def road_neighbours(places: dict) -> dict[int, set[int]]:
    """Place id -> the places a driven (``road``) place edge joins it to, in the planner's place layer."""
    road: dict[int, set[int]] = {}
    for edge in places.get("edges", []):
        if edge.get("kind") == "road":
            road.setdefault(edge["a"], set()).add(edge["b"])
            road.setdefault(edge["b"], set()).add(edge["a"])
    return road


@dataclass(frozen=True)
class SharedKeyframe:
    """A keyframe on a street another vehicle drove: its vehicle, frame, place, and the vehicles of that place
    and of each of the place's road neighbours."""

    label: str
    frame: int
    place: int | None
    place_vehicles: frozenset[str]
    neighbour_vehicles: dict[int, frozenset[str]]

    @property
    def joined(self) -> bool:
        return len(self.place_vehicles) > 1

    @property
    def chained(self) -> bool:
        return self.joined or any(v - {self.label} for v in self.neighbour_vehicles.values())


def shared_keyframes(graph: dict, truth: np.ndarray, radius: float) -> list[SharedKeyframe]:
    """The keyframes that stand (truly) within ``radius`` of another vehicle's keyframe, in id order."""
    nodes = [n for n in graph["nodes"] if n["frame_index"] % FRAME_STRIDE < len(truth)]
    nodes.sort(key=lambda n: n["id"])
    places = graph.get("places") or {}
    place_of = {member: place["id"] for place in places.get("nodes", []) for member in place.get("keyframes", [])}
    vehicles: dict[int, set[str]] = {}
    for kf, pid in place_of.items():
        vehicles.setdefault(pid, set()).add(str(label_of(kf)))
    road = road_neighbours(places)
    xz = np.array([truth[n["frame_index"] % FRAME_STRIDE][[0, 2], 3] for n in nodes]).reshape(-1, 2)
    labels = np.array([str(label_of(n["id"])) for n in nodes])
    out = []
    for k, node in enumerate(nodes):
        others = labels != labels[k]
        if not (others.any() and np.linalg.norm(xz[others] - xz[k], axis=1).min() <= radius):
            continue
        pid = place_of.get(node["id"])
        out.append(SharedKeyframe(labels[k], node["frame_index"] % FRAME_STRIDE, pid,
                                  frozenset(vehicles.get(pid, ())),
                                  {n: frozenset(vehicles.get(n, ())) for n in sorted(road.get(pid, ()))}))
    return out


def shared_streets(graph: dict, truth: np.ndarray, radius: float) -> tuple[int, int, int]:
    """Keyframes on a street another vehicle drove (truly within ``radius`` of one of its keyframes), and of
    them: those whose place holds another vehicle's keyframe too (``joined``), and those on one chain of places
    with the other vehicles (``chained``: joined, or a road neighbour of its place holds one).

    Why both: places are laid where keyframes fall, so where one vehicle's keyframes lie 4-8 m apart the other
    vehicle's keyframes can fall in the gaps and found places of their own *in series* with the first one's
    (31 - 271 - 32 - 272 - 33, alternating): one chain, though such a place holds one vehicle only. Two parallel
    chains, one per vehicle (the failure the target is about), fail both counts: their road neighbours are
    their own vehicle's places.
    """
    found = shared_keyframes(graph, truth, radius)
    return len(found), sum(k.joined for k in found), sum(k.chained for k in found)


def single_vehicle_places(found: list[SharedKeyframe]) -> list[str]:
    """The shared-street keyframes whose place holds only their own vehicle, each with its place's road
    neighbours' vehicles (what ``chained`` looks at), for reading one by one."""
    return [f"- {k.label} frame {k.frame}: place {k.place} (vehicles {sorted(k.place_vehicles)}), road neighbours "
            + ", ".join(f"{n} {sorted(v)}" for n, v in k.neighbour_vehicles.items())
            for k in found if len(k.place_vehicles) == 1]


def evaluate_saved(graph_file: Path, truth_file: Path, radius: float) -> int:
    """``--evaluate-graph``: the shared-street figures of a saved merged map (no run)."""
    graph = json.loads(graph_file.read_text())
    truth = np.loadtxt(truth_file).reshape(-1, 3, 4)
    found = shared_keyframes(graph, truth, radius)
    print(f"{graph_file}: {len(graph['nodes'])} keyframes; on shared streets {len(found)}: on one chain of places "
          f"with the other vehicle {sum(k.chained for k in found)}, in a place holding another vehicle's keyframe "
          f"{sum(k.joined for k in found)}")
    print("\n".join(single_vehicle_places(found)))
    return 0


def landmarks(graph: dict, root: Path) -> dict[str, tuple[int, int]]:
    from mopp.map_truth import distinct_truth, map_totals

    truth = distinct_truth(json.loads((root / "sequences" / "00" / "vehicles.json").read_text()))
    counted = map_totals(graph["places"]) if graph.get("places") else {}
    return {c: (counted.get(c, 0), truth[c]) for c in truth}


def dropped(run: FleetRun) -> str:
    return ", ".join(f"{name} {s.get('counters', {}).get('frames_dropped_by_queue', 0)}"
                     for name, s in run.slam_stats.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", help="KITTI poses file the town is built around (default: the built-in route)")
    parser.add_argument("--frames", type=int, help="keep the first N frames of the drive")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--vehicles", type=int, default=3)
    parser.add_argument("--overlap", type=int, default=30)
    parser.add_argument("--rate", type=float, default=0.3)
    parser.add_argument("--single-rate", type=float, default=None,
                        help="replay rate of the single-vehicle run (default: --rate; one stack holds more)")
    parser.add_argument("--shared-radius", type=float, default=3.0)
    parser.add_argument("--root", default=os.environ.get("MOPP_CACHE", str(Path(tempfile.gettempdir()) / "mopp-bench")))
    parser.add_argument("--label", default="default")
    parser.add_argument("--skip-single", action="store_true", help="only the fleet run")
    parser.add_argument("--evaluate-graph", type=Path, metavar="JSON",
                        help="only evaluate the shared streets of a saved merged map (fleet-graph.json of an earlier "
                             "run) against the truth poses of --truth")
    parser.add_argument("--truth", type=Path, help="the rendered town's poses file, for --evaluate-graph")
    args = parser.parse_args(argv)
    if args.evaluate_graph:
        if not args.truth:
            parser.error("--evaluate-graph needs --truth (the rendered town's poses/00.txt)")
        return evaluate_saved(args.evaluate_graph, args.truth, args.shared_radius)
    logging.basicConfig(level=logging.WARNING)
    log = logging.getLogger("bench.fleet")
    root, frames = render(args)
    truth = np.loadtxt(root / "poses" / "00.txt").reshape(-1, 3, 4)
    out = Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    parts = split_drive(frames, args.vehicles, args.overlap)
    timings: dict[str, dict[str, float]] = {"fleet": {}, "single": {}}
    started = time.perf_counter()
    fleet = asyncio.run(fleet_run(root, "00", parts, args.rate, out / "fleet", log, timings=timings["fleet"]))
    single = None if args.skip_single else asyncio.run(
        fleet_run(root, "00", [(0, frames)], args.single_rate or args.rate, out / "single", log,
                  timings=timings["single"]))
    load = os.getloadavg()[0]
    shared = os.environ.get("MOPP_SHARED")
    command = " ".join(argv if argv is not None else __import__("sys").argv[1:])
    if shared:
        command = command.replace(str(Path(shared)), "<shared>")
    rows = [f"# Fleet map: {args.vehicles} vehicles against one ({DATE})", "",
            f"Machine: {platform.machine()}, {os.cpu_count()} cores (AMD EPYC, AVX2) shared with other engineers' jobs "
            f"(1-min load average {load:.1f} at the end). Command: `python -m bench.bench_fleet "
            f"{command}`. Drive: {frames} frames of the synthetic town "
            f"({'around ' + Path(args.poses).name if args.poses else 'built-in route'}, seed {args.seed}); parts "
            f"{parts}; replay rate {args.rate} (fleet), {args.single_rate or args.rate} (single); "
            f"{time.perf_counter() - started:.0f} s in all.", "",
            "| | fleet | single vehicle | target |", "|---|---|---|---|"]
    fleet_ate, per_vehicle = keyframe_ate(fleet.graph, truth)
    single_ate = keyframe_ate(single.graph, truth)[0] if single else float("nan")
    names = {v["label"]: n for n, v in fleet.summary.get("vehicles", {}).items()}
    rows.append(f"| keyframes | {len(fleet.graph['nodes'])} | {len(single.graph['nodes']) if single else '-'} | |")
    rows.append(f"| fragments | {len({v['fragment'] for v in fleet.summary['vehicles'].values()})} | 1 | 1 |")
    verdict = "no single run (--skip-single)" if single is None else \
        f"{'met' if fleet_ate <= 1.2 * single_ate else 'NOT met'} ({fleet_ate / single_ate:.2f}x)"
    rows.append(f"| keyframe ATE, ground plane, one alignment (m) | {fleet_ate:.2f} | "
                f"{'-' if single is None else f'{single_ate:.2f}'} | fleet <= 1.2x single: {verdict} |")
    lm_fleet, lm_single = landmarks(fleet.graph, root), landmarks(single.graph, root) if single else {}
    for cls, (counted, true) in lm_fleet.items():
        within = abs(counted - true) <= 0.1 * true
        rows.append(f"| distinct {cls} (truth {true}) | {counted} | {lm_single.get(cls, ('-',))[0]} | within 10 %: "
                    f"{'met' if within else 'NOT met'} |")
    shared, joined, chained = shared_streets(fleet.graph, truth, args.shared_radius)
    rows.append(f"| keyframes on shared streets on one chain of places with the other vehicle | {chained} / "
                f"{shared} | - | all: {'met' if shared and chained == shared else 'NOT met'} |")
    rows.append(f"| of them, in a place holding another vehicle's keyframe too | {joined} / {shared} | - | |")
    counters = fleet.fleet_stats.get("counters", {})
    rows.append(f"| SLAM frames dropped (queue) | {dropped(fleet)} | {dropped(single) if single else '-'} | 0 |")
    rows += ["", "Per vehicle, keyframe error after the one alignment: "
             + ", ".join(f"{names.get(lb, lb)} {e:.2f} m" for lb, e in per_vehicle.items()),
             "", "Fleet counters: " + ", ".join(f"{k} {counters.get(k, 0)}" for k in (
                 "descriptors", "descriptors_refused", "verify_asked", "inter_loops", "inter_loops_accepted",
                 "inter_loops_rejected", "verify_refused", "relative_poses_refused", "merge_errors", "merges")),
             "", "Timings (s): " + json.dumps({k: {n: round(v, 1) for n, v in t.items()} for k, t in timings.items()})]
    from mopp.fleet_plot import draw_fleet_map

    results = REPO / "bench" / "results"
    # The merged maps themselves, for offline analysis (place membership, landmarks); they hold poses and
    # counts of the synthetic town only.
    (out / "fleet-graph.json").write_text(json.dumps(fleet.graph))
    if single:
        (out / "single-graph.json").write_text(json.dumps(single.graph))
    picture = draw_fleet_map(fleet.graph, results / f"fleet-{args.label}-{DATE}.png", names, true_track(root, "00"),
                             title=f"{args.vehicles} vehicles merged")
    rows += ["", f"Picture: {picture.name}", "", f"Merged maps (JSON): {out}"]
    text = "\n".join(rows) + "\n"
    (results / f"fleet-{args.label}-{DATE}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
