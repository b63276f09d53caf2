"""Pictures of a map and a plan: the keyframe graph with each Pareto path, and the Pareto front.

``draw_plan(graph, plan, "plan.png")`` takes the JSON of ``mopp/graph`` and of a ``mopp/plan``
reply. ``mopp plot`` draws from saved JSON files or straight from a running planner.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no screen on servers and CI
import matplotlib.pyplot as plt  # noqa: E402

EDGE_STYLE = {
    "odometry": {"color": "0.65", "lw": 1.0, "ls": "-"},
    "loop": {"color": "tab:red", "lw": 1.6, "ls": "--"},
    "proximity": {"color": "tab:blue", "lw": 1.0, "ls": ":"},
    "closest": {"color": "tab:purple", "lw": 1.4, "ls": "-."},
}


def _positions(graph: dict) -> dict[int, tuple[float, float]]:
    # Bird's eye view of the KITTI camera frame: x to the right, z forward (y points down).
    return {n["id"]: (n["position"][0], n["position"][2]) for n in graph["nodes"]}


def path_colours(n: int) -> list:
    """Distinct colours for n paths (tab10 while it lasts), shared by the map and the front."""
    if n <= 10:
        return [plt.cm.tab10(i) for i in range(n)]
    return [plt.cm.turbo(i / (n - 1)) for i in range(n)]


def draw_map(ax, graph: dict, plan: dict | None = None) -> None:
    """Keyframe graph (edges styled by kind) and, when given, every path of ``plan`` in its colour."""
    pos = _positions(graph)
    drawn = set()
    for edge in graph["edges"]:
        style = EDGE_STYLE.get(edge["kind"], EDGE_STYLE["odometry"])
        (xa, za), (xb, zb) = pos[edge["a"]], pos[edge["b"]]
        label = edge["kind"] if edge["kind"] not in drawn else None
        drawn.add(edge["kind"])
        ax.plot([xa, xb], [za, zb], label=label, zorder=1, **style)
    xs, zs = zip(*pos.values()) if pos else ((), ())
    ax.scatter(xs, zs, s=6, color="0.3", zorder=2, label="keyframes")
    if plan:
        colours = path_colours(len(plan["paths"]))
        for i, (path, colour) in enumerate(zip(plan["paths"], colours)):
            px, pz = zip(*(pos[n] for n in path["nodes"])) if path["nodes"] else ((), ())
            cost = ", ".join(f"{name} {value:.5g}" for name, value in zip(plan["objectives"], path["cost"]))
            ax.plot(px, pz, color=colour, lw=3.2 - 1.8 * i / max(1, len(plan["paths"])), alpha=0.85, zorder=3,
                    label=f"path {i + 1}: {cost}")
        for node, marker, name in ((plan["start"], "o", "start"), (plan["goal"], "*", "goal")):
            x, z = pos[node]
            ax.scatter([x], [z], s=180, marker=marker, color="tab:green" if name == "start" else "tab:red",
                       edgecolor="black", zorder=5, label=f"{name} (keyframe {node})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    # Below the map, so that it never hides a path or the start and goal markers.
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=2, frameon=False)


def draw_front(ax, plan: dict) -> None:
    """The Pareto front: first objective against the second (the third, if any, in each label)."""
    objectives = plan["objectives"]
    costs = [p["cost"] for p in plan["paths"]]
    if not costs:
        ax.text(0.5, 0.5, plan.get("reason") or "no path", ha="center", transform=ax.transAxes)
        return
    x = [c[0] for c in costs]
    y = [c[1] if len(c) > 1 else 0 for c in costs]
    ax.scatter(x, y, c=path_colours(len(costs)), s=80, edgecolor="black", zorder=3)
    for i, (xi, yi) in enumerate(zip(x, y)):
        extra = f" ({objectives[2]} {costs[i][2]:g})" if len(objectives) > 2 else ""
        ax.annotate(f"{i + 1}{extra}", (xi, yi), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax.set_xlabel(objectives[0])
    ax.set_ylabel(objectives[1] if len(objectives) > 1 else "")
    ax.set_title(f"Pareto front ({len(costs)} path(s){'' if plan.get('complete', True) else ', incomplete'})")
    ax.grid(alpha=0.3)


def draw_plan(graph: dict, plan: dict | None, out: str | Path) -> Path:
    """Write the map (with the plan's paths) and, for a plan, its Pareto front to ``out`` (PNG)."""
    fig, axes = plt.subplots(1, 2 if plan else 1, figsize=(15 if plan else 8, 8.5), squeeze=False)
    draw_map(axes[0][0], graph, plan)
    title = f"MOPP map: {len(graph['nodes'])} keyframes, {len(graph['edges'])} edges"
    if plan:
        title += f"; Pareto paths from {plan['start']} to {plan['goal']}"
        draw_front(axes[0][1], plan)
    axes[0][0].set_title(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mopp plot", description="Draw a map and a plan as a PNG picture.")
    parser.add_argument("--graph", required=True, help="JSON of mopp/graph (e.g. saved by mopp demo)")
    parser.add_argument("--plan", help="JSON of a mopp/plan reply (mopp plan --json > plan.json)")
    parser.add_argument("--out", default="mopp-plan.png", help="PNG to write (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        graph = json.loads(Path(args.graph).read_text())
        plan = json.loads(Path(args.plan).read_text()) if args.plan else None
    except (OSError, json.JSONDecodeError) as exc:
        print(f"mopp plot: cannot read input: {exc}", file=sys.stderr)
        return 2
    print(f"picture written to {draw_plan(graph, plan, args.out)}")
    return 0
