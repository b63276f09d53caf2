"""The fleet bench's shared-street measure: places in series with the other vehicle's count as one chain,
two parallel chains of places (one per vehicle) do not."""

import numpy as np

from bench.bench_fleet import shared_streets
from mopp.fleet_demo import FRAME_STRIDE
from shared.keyframe_id import labeled_id


def street_graph(series: bool) -> tuple[dict, np.ndarray]:
    """Vehicle a's keyframes every 6 m along z, b's every 6 m in between (frames 0-4 and 10-14 of the truth).

    ``series``: every keyframe its own place, the places in road order a0-b0-a1-b1-... (b filled a's gaps);
    else two chains of places, a's and b's, each joined only along its own vehicle."""
    truth = np.tile(np.eye(4)[:3], (20, 1, 1))
    nodes, places, edges = [], [], []
    order = []
    for k in range(5):
        for label, z, frame in (("a", 6.0 * k, k), ("b", 6.0 * k + 3.0, 10 + k)):
            kf = labeled_id(label, k)
            truth[frame, :, 3] = (0.0, 0.0, z)
            nodes.append({"id": kf, "frame_index": (0 if label == "a" else 1) * FRAME_STRIDE + frame,
                          "position": [0.0, 0.0, z]})
            places.append({"id": len(places), "keyframes": [kf]})
            order.append((label, len(places) - 1))
    if series:
        edges = [{"a": p, "b": p + 1, "kind": "road"} for p in range(len(places) - 1)]
    else:
        for label in "ab":
            chain = [p for lb, p in order if lb == label]
            edges += [{"a": p, "b": q, "kind": "road"} for p, q in zip(chain, chain[1:])]
    return {"nodes": nodes, "places": {"nodes": places, "edges": edges}}, truth


def test_places_in_series_are_one_chain_and_parallel_chains_are_not():
    graph, truth = street_graph(series=True)
    assert shared_streets(graph, truth, radius=3.0) == (10, 0, 10)  # no place holds both, yet one chain
    graph, truth = street_graph(series=False)
    assert shared_streets(graph, truth, radius=3.0) == (10, 0, 0)  # two chains side by side
    # b's first keyframe moved into a's first place: both keyframes of that place are joined and chained, and
    # so is a's next one, whose place now joins the other vehicle's there; the rest stay two chains
    graph["places"]["nodes"][1]["keyframes"].remove(labeled_id("b", 0))
    graph["places"]["nodes"][0]["keyframes"].append(labeled_id("b", 0))
    assert shared_streets(graph, truth, radius=3.0) == (10, 2, 3)
