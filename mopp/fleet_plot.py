"""A picture of the fleet's merged map: every keyframe coloured by the vehicle that made it, the true route
underneath, and the inter-vehicle loops; readable at city scale (thin lines, no node markers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.keyframe_id import label_of


def draw_fleet_map(graph: dict, out: str | Path, names: dict[str, str] | None = None,
                   truth: np.ndarray | None = None, title: str = "merged fleet map") -> Path:
    """Write the bird's-eye picture of ``graph`` (``mopp/graph`` JSON of the fleet's planner) to ``out``.

    ``names`` maps a keyframe label to the vehicle's name for the legend; ``truth`` is an optional (N, 2) x, z
    polyline of the true drive, drawn grey underneath."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = names or {}
    position = {n["id"]: (n["position"][0], n["position"][2]) for n in graph["nodes"]}
    fig, ax = plt.subplots(figsize=(10, 10), dpi=120)
    if truth is not None and len(truth):
        ax.plot(truth[:, 0], truth[:, 1], color="0.85", lw=4.0, zorder=0, label="true route")
    labels = sorted({str(label_of(i)) for i in position})
    colours = {label: plt.cm.tab10(k % 10) for k, label in enumerate(labels)}
    for label in labels:
        ids = sorted(i for i in position if str(label_of(i)) == label)
        xy = np.array([position[i] for i in ids])
        ax.plot(xy[:, 0], xy[:, 1], color=colours[label], lw=1.2, label=names.get(label, label))
    for edge in graph["edges"]:
        a, b = edge["a"], edge["b"]
        if label_of(a) != label_of(b) and a in position and b in position:
            ax.plot([position[a][0], position[b][0]], [position[a][1], position[b][1]], color="k", lw=0.6, alpha=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"{title}: {len(position)} keyframes, {len(labels)} vehicles (black: edges between vehicles)")
    ax.legend(loc="best")
    fig.tight_layout()
    path = Path(out)
    fig.savefig(path)
    plt.close(fig)
    return path


__all__ = ["draw_fleet_map"]
