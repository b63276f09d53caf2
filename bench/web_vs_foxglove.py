"""What the web page draws and what the Foxglove bridge sends, for the same saved map and plan, side by side.

    .venv/bin/mopp demo --web --out run                  # run/graph.json, run/plan.json
    .venv/bin/python -m bench.web_vs_foxglove --graph run/graph.json --plan run/plan.json [--out FILE.md]

The Foxglove side is the bridge's own code (mopp/foxglove_bridge.py ``graph_scene``, ``paths_scene``,
``camera_messages``): the topics it logs and, on ``/map/scene`` and ``/plan/paths``, each SceneEntity with its
primitives. The web side is what app.js draws from the same ``mopp/graph`` reply. Needs foxglove-sdk.
No Foxglove app is started: this says what the messages hold, not how a 3D panel renders them.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

from mopp.export import graph_layers
from mopp.foxglove_bridge import TOPICS, camera_messages, foxglove, graph_scene, paths_scene

PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def decoded(message):
    """A foxglove-sdk message (opaque, Rust-backed) read back through its own protobuf schema."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schema = message.get_schema()
    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(message.encode())


def scene_rows(scene) -> list[str]:
    """One line per entity: id, and the count of each primitive kind (lines: their points). Entities of one
    kind with an id each (``keyframe/<id>``, ``place/<id>``: one per item, clickable) are summed in one line."""
    rows = []
    grouped: dict[str, Counter] = {}
    for entity in decoded(scene).entities:
        kind_of, _, item = entity.id.rpartition("/")
        if kind_of in ("keyframe", "place") and item.isdigit():
            counts = grouped.setdefault(kind_of, Counter())
            counts["entities"] += 1
            for kind in PRIMITIVES:
                counts[kind] += len(list(getattr(entity, kind, None) or []))
            continue
        parts = []
        for kind in PRIMITIVES:
            items = list(getattr(entity, kind, None) or [])
            if kind == "lines" and items:
                parts.append(f"{len(items)} line(s), {sum(len(line.points) for line in items)} points")
            elif items:
                parts.append(f"{len(items)} {kind}")
        metadata = list(getattr(entity, "metadata", None) or [])
        rows.append(f"`{entity.id}`: {', '.join(parts) or 'empty'}"
                    + (f"; metadata {', '.join(f'{m.key}={m.value}' for m in metadata)}" if metadata else ""))
    for kind_of, counts in grouped.items():
        primitives = ", ".join(f"{n} {kind}" for kind, n in counts.items() if kind != "entities" and n)
        rows.append(f"`{kind_of}/<id>`: {counts['entities']} entities with a label and metadata ({primitives})")
    return rows


def web_rows(graph: dict, plan: dict) -> list[str]:
    layers = graph_layers(graph)
    kinds = Counter(e.get("kind") for e in graph.get("edges", []))
    classes = Counter(v.get("class") for v in layers["vehicles"])
    return [f"{len(graph.get('nodes', []))} keyframe dots; edges by kind (dash pattern): {dict(sorted(kinds.items()))}",
            f"{len(layers['places'])} place rings, {len(layers['segments'])} segment lines",
            f"landmarks by class (symbol): {dict(sorted(classes.items()))}",
            "the vehicle's pose (disc and heading), the camera thumbnail, the legend, the scale bar"
            + (", the north arrow" if graph.get("georeference") else " (no north: no GNSS fit)"),
            f"{len(plan.get('paths', []))} route polylines, the cost table and the Pareto front chart; S and G marks"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--graph", type=Path, required=True)
    parser.add_argument("--plan", type=Path, required=True)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if foxglove is None:
        print("web_vs_foxglove: foxglove-sdk is not installed (pip install -e '.[foxglove]')", file=sys.stderr)
        return 2
    graph, plan = json.loads(args.graph.read_text()), json.loads(args.plan.read_text())
    from foxglove import messages as fm

    stamp = fm.Timestamp(sec=0, nsec=0)
    nodes = [n for n in graph.get("nodes", []) if len(n.get("pose") or []) == 12]
    where = ""
    if nodes:
        t = decoded(camera_messages(nodes[-1]["pose"], stamp)[1]).translation
        where = f", at ({t.x:.1f}, {t.y:.1f}, {t.z:.1f}) m in `map` (z up)"
    lines = ["## Foxglove bridge (mopp foxglove), the same map and plan", "",
             f"Topics: {', '.join(f'`{t}`' for t in TOPICS)}.", "",
             f"- `/slam/keyframes` (PosesInFrame): {len(nodes)} poses in frame `map`",
             f"- `/slam/pose` (PoseInFrame) and `/tf` (FrameTransform `map` -> `camera`): the latest keyframe{where}",
             "- `/camera/left` (CompressedImage, JPEG at full resolution, every frame)",
             "- `/map/scene` (SceneUpdate):"]
    lines += [f"  - {row}" for row in scene_rows(graph_scene(graph, stamp))]
    lines += ["- `/plan/paths` (SceneUpdate, a deletion of all, then):"]
    lines += [f"  - {row}" for row in scene_rows(paths_scene(plan, graph, stamp))]
    lines += ["- `/plan/result` (JSON): the planner's reply", "",
              "## The web page (mopp web), the same map and plan", ""]
    lines += [f"- {row}" for row in web_rows(graph, plan)]
    print("\n".join(lines))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
