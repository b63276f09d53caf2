"""Ground-truth per-edge counts of a synthetic drive (mopp/synth/truth.py)."""

from __future__ import annotations

from mopp.synth.truth import edge_counts, passes


def frames_json(views: dict[int, list[tuple[int, str, int, float]]]) -> dict:
    """views: frame -> [(vehicle id, class, box width, visible fraction)]."""
    return {"frames": {str(f): [{"id": i, "class": c, "box": [100, 100, 100 + w, 150], "visible_fraction": v}
                                for i, c, w, v in items] for f, items in views.items()}}


def test_a_vehicle_counts_once_on_the_edge_where_its_third_countable_frame_falls():
    views = {f: [(1, "car", 60, 0.9)] for f in range(8, 14)}  # frames 8..13; third countable frame: 10
    counts = edge_counts(frames_json(views), [(0, 1, 0, 9), (1, 2, 9, 20)])
    assert counts == {(0, 1): {"car": 0, "truck": 0}, (1, 2): {"car": 1, "truck": 0}}
    counts = edge_counts(frames_json(views), [(0, 1, 0, 10), (1, 2, 10, 20)])
    assert counts[(0, 1)]["car"] == 1 and counts[(1, 2)]["car"] == 0


def test_too_small_hidden_or_brief_views_do_not_count():
    views = {1: [(1, "car", 20, 1.0), (2, "truck", 80, 0.1), (3, "car", 80, 1.0)],
             2: [(1, "car", 20, 1.0), (2, "truck", 80, 0.1), (3, "car", 80, 1.0)],
             3: [(1, "car", 20, 1.0), (2, "truck", 80, 0.1)]}
    assert edge_counts(frames_json(views), [(0, 1, 0, 10)])[(0, 1)] == {"car": 0, "truck": 0}


def test_a_street_driven_twice_passes_its_cars_twice():
    views = {f: [(7, "truck", 90, 1.0)] for f in [*range(10, 15), *range(60, 65)]}
    counts = edge_counts(frames_json(views), [(0, 1, 0, 30), (1, 2, 30, 80)])
    assert counts[(0, 1)]["truck"] == 1 and counts[(1, 2)]["truck"] == 1
    assert len(passes([(f, "truck") for f in [1, 2, 3, 30, 31]], max_gap=10)) == 2
