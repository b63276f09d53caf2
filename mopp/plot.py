"""Pictures of a map and a plan: the keyframe graph with each Pareto path, and the Pareto front.

``draw_plan(graph, plan, "plan.png")`` takes the JSON of ``mopp/graph`` and of a ``mopp/plan``
reply. ``mopp plot`` draws from saved JSON files or straight from a running planner.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EDGE_STYLE = {
    "odometry": {"color": "0.65", "lw": 1.0, "ls": "-"},
    "loop": {"color": "tab:red", "lw": 1.6, "ls": "--"},
    "proximity": {"color": "tab:blue", "lw": 1.0, "ls": ":"},
    "closest": {"color": "tab:purple", "lw": 1.4, "ls": "-."},
    "road": {"color": "0.6", "lw": 1.2, "ls": "-"},
    "junction": {"color": "tab:blue", "lw": 1.0, "ls": ":"},
}


HIGHLIGHTED = 8  # routes drawn in colour and labelled; the others are thin grey (thinning.py chooses)
VEHICLE_STYLE = {"car": ("s", "tab:blue"), "truck": ("^", "tab:orange")}


def _pyplot():
    """matplotlib's pyplot on the Agg backend (files only: no screen on servers and CI), loaded on first
    drawing, so that `mopp plot --help` does not pay for it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _positions(layer: dict) -> dict[int, tuple[float, float]]:
    # Bird's eye view of the KITTI camera frame: x to the right, z forward (y points down).
    return {n["id"]: (n["position"][0], n["position"][2]) for n in layer["nodes"]}


def path_colours(n: int) -> list:
    """Distinct colours for n paths (tab10 while it lasts), shared by the map and the front."""
    plt = _pyplot()
    if n <= 10:
        return [plt.cm.tab10(i) for i in range(n)]
    return [plt.cm.turbo(i / (n - 1)) for i in range(n)]


def highlighted_paths(plan: dict) -> list[int]:
    """Indices of the routes to draw in colour: all of them up to HIGHLIGHTED, else the thinned choice."""
    from services.planner.search.thinning import thin_routes

    costs = [p["cost"] for p in plan["paths"]]
    return list(range(len(costs))) if len(costs) <= HIGHLIGHTED else thin_routes(costs, HIGHLIGHTED)


def _plan_layer(graph: dict, plan: dict | None) -> tuple[dict, str]:
    """The layer to draw: the place layer for a place plan (or no plan) when the graph has one."""
    places = graph.get("places")
    if places and places.get("nodes") and (plan is None or plan.get("layer", "keyframes") == "places"):
        return places, "places"
    return graph, "keyframes"


def draw_map(ax, graph: dict, plan: dict | None = None) -> None:
    """The map (place or keyframe layer, edges styled by kind, landmarks as markers) and the plan's routes."""
    layer, name = _plan_layer(graph, plan)
    pos = _positions(layer)
    drawn = set()
    for edge in layer["edges"]:
        style = EDGE_STYLE.get(edge["kind"], EDGE_STYLE["odometry"])
        (xa, za), (xb, zb) = pos[edge["a"]], pos[edge["b"]]
        label = edge["kind"] if edge["kind"] not in drawn else None
        drawn.add(edge["kind"])
        ax.plot([xa, xb], [za, zb], label=label, zorder=1, **style)
    if name == "keyframes":
        xs, zs = zip(*pos.values()) if pos else ((), ())
        ax.scatter(xs, zs, s=4, color="0.3", zorder=2, label="keyframes")
    for cls, (marker, colour) in VEHICLE_STYLE.items():
        found = [v["position"] for v in graph.get("vehicles", []) if v["class"] == cls]
        if found:
            ax.scatter([p[0] for p in found], [p[2] for p in found], s=7, marker=marker, color=colour,
                       alpha=0.6, zorder=2, label=f"{cls} landmarks ({len(found)})")
    if plan:
        _draw_routes(ax, plan, pos, name)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    # Below the map, so that it never hides a path or the start and goal markers.
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=2, frameon=False)


def _route_points(path: dict, pos: dict, layer: str) -> list[tuple[float, float]]:
    nodes = path["places"] if layer == "places" and "places" in path else path["nodes"]
    return [pos[n] for n in nodes if n in pos]


def _draw_routes(ax, plan: dict, pos: dict, layer: str) -> None:
    chosen = highlighted_paths(plan)
    others = [i for i in range(len(plan["paths"])) if i not in set(chosen)]
    for k, i in enumerate(others):
        pts = _route_points(plan["paths"][i], pos, layer)
        if pts:
            ax.plot(*zip(*pts), color="0.55", lw=0.6, alpha=0.5, zorder=2,
                    label=f"{len(others)} other Pareto paths" if k == 0 else None)
    colours = path_colours(len(chosen))
    for rank, (i, colour) in enumerate(zip(chosen, colours)):
        path = plan["paths"][i]
        pts = _route_points(path, pos, layer)
        cost = ", ".join(f"{name} {value:.4g}" for name, value in zip(plan["objectives"], path["cost"]))
        if pts:
            ax.plot(*zip(*pts), color=colour, lw=3.4 - 2.0 * rank / max(1, len(chosen)), alpha=0.85, zorder=3,
                    label=f"route {rank + 1}: {cost}")
    first = plan["paths"][0] if plan["paths"] else None
    if first is not None:
        ends = _route_points(first, pos, layer)
        for (x, z), marker, name in ((ends[0], "o", "start"), (ends[-1], "*", "goal")):
            ax.scatter([x], [z], s=180, marker=marker, color="tab:green" if name == "start" else "tab:red",
                       edgecolor="black", zorder=5, label=f"{name} (keyframe {plan[name]})")


def draw_front(ax, plan: dict) -> None:
    """The Pareto front: first objective against the second (the third, if any, as the labels and colour).

    Every path is a grey dot; the highlighted routes (at most HIGHLIGHTED) are large, coloured and numbered as
    on the map, so the picture stays readable with hundreds of paths."""
    objectives = plan["objectives"]
    costs = [p["cost"] for p in plan["paths"]]
    if not costs:
        ax.text(0.5, 0.5, plan.get("reason") or "no path", ha="center", transform=ax.transAxes)
        return
    x = [c[0] for c in costs]
    y = [c[1] if len(c) > 1 else 0 for c in costs]
    ax.scatter(x, y, s=10, color="0.6", zorder=2, label=f"all {len(costs)} Pareto paths")
    chosen = highlighted_paths(plan)
    ax.scatter([x[i] for i in chosen], [y[i] for i in chosen], c=path_colours(len(chosen)), s=90,
               edgecolor="black", zorder=3)
    for rank, i in enumerate(chosen):
        extra = f" ({objectives[2]} {costs[i][2]:g})" if len(objectives) > 2 else ""
        ax.annotate(f"{rank + 1}{extra}", (x[i], y[i]), textcoords="offset points",
                    xytext=(7, 5 if rank % 2 == 0 else -11), fontsize=8)
    ax.set_xlabel(objectives[0])
    ax.set_ylabel(objectives[1] if len(objectives) > 1 else "")
    ax.set_title(f"Pareto front ({len(costs)} path(s){'' if plan.get('complete', True) else ', incomplete'}; "
                 f"{len(chosen)} routes highlighted)")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)


def draw_plan(graph: dict, plan: dict | None, out: str | Path) -> Path:
    """Write the map (with the plan's paths) and, for a plan, its Pareto front to ``out`` (PNG)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2 if plan else 1, figsize=(16 if plan else 9, 9), squeeze=False)
    draw_map(axes[0][0], graph, plan)
    layer, name = _plan_layer(graph, plan)
    title = f"MOPP map: {len(graph['nodes'])} keyframes"
    if name == "places":
        title += f" -> {len(layer['nodes'])} places, {len(layer.get('segments', []))} segments"
    if plan:
        title += f"\nPareto routes from keyframe {plan['start']} to {plan['goal']} ({name} layer)"
        draw_front(axes[0][1], plan)
    axes[0][0].set_title(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    from mopp.options.vocabulary import add_plan_file_argument

    parser = argparse.ArgumentParser(prog="mopp plot", description="Draw a map and a plan as a PNG picture.")
    parser.add_argument("--graph", required=True, help="JSON of mopp/graph (e.g. saved by mopp demo)")
    add_plan_file_argument(parser, help="JSON of a mopp/plan reply (mopp plan --json > plan.json)")
    parser.add_argument("--out", default="mopp-plan.png", help="PNG to write (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        graph = json.loads(Path(args.graph).read_text())
        plan = json.loads(Path(args.plan_file).read_text()) if args.plan_file else None
    except (OSError, json.JSONDecodeError) as exc:
        print(f"mopp plot: cannot read input: {exc}", file=sys.stderr)
        return 2
    print(f"picture written to {draw_plan(graph, plan, args.out)}")
    return 0
