"""The planner's objectives: what each one is called, whether it is whole-numbered, and what an edge costs.

This is the one place where an objective is declared. Both layers of the map price their edges through it:
the keyframe layer (:mod:`services.planner.map.graph`: an edge between two keyframes) and the place layer
(:mod:`services.planner.map.place_layer`: an edge between two places). Each layer gathers the plain facts
of an edge in an :class:`EdgeFacts` (its length, and the objects of each class counted on it), and
:func:`edge_costs` turns them into one cost per objective.

Today's objectives are ``distance`` (metres) and one count per detected class (``car``, ``truck``,
``stop sign``, ...). Adding one (a time, a risk) is a new :class:`Objective` in :func:`objectives_for`
and, if it needs a fact no layer gathers yet, a new field of :class:`EdgeFacts` filled by both layers;
``docs/planner-search.md`` ("Adding an objective") walks through it.

``integral`` says that every edge cost is a whole number, so path sums are too. The search does not trust
it blindly (the compiled graph checks the actual numbers before it picks the integer-only kernels), but it
is the objective's promise, which the tests hold each declared objective to.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

__all__ = ["DISTANCE", "EdgeFacts", "Objective", "count_of", "edge_costs", "objective_names", "objectives_for"]

DISTANCE = "distance"


@dataclass(frozen=True)
class EdgeFacts:
    """What a layer knows about one edge: its length in metres and the objects counted on it, per class."""

    length: float
    counts: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Objective:
    """One objective: its ``name`` (as in plan requests and replies), ``integral`` (whole-numbered edge
    costs), and ``cost`` (an edge's non-negative cost from its facts)."""

    name: str
    integral: bool
    cost: Callable[[EdgeFacts], float]


def _length(facts: EdgeFacts) -> float:
    return float(facts.length)


def count_of(cls: str) -> Objective:
    """The objective "how many objects of class ``cls`` a path passes" (0 where none were counted)."""

    def count(facts: EdgeFacts) -> float:
        return float(facts.counts.get(cls, 0.0))

    return Objective(cls, True, count)


def objectives_for(classes: Sequence[str]) -> tuple[Objective, ...]:
    """The map's objectives, in order: ``distance``, then one count per class.

    >>> [(o.name, o.integral) for o in objectives_for(["car", "truck"])]
    [('distance', False), ('car', True), ('truck', True)]
    """
    return (Objective(DISTANCE, False, _length), *(count_of(cls) for cls in classes))


def objective_names(classes: Sequence[str]) -> tuple[str, ...]:
    """Just the names of :func:`objectives_for` (what plan requests may name)."""
    return tuple(o.name for o in objectives_for(classes))


def edge_costs(objectives: Sequence[Objective], facts: EdgeFacts) -> dict[str, float]:
    """One cost per objective for an edge, keyed by name, in the objectives' order.

    >>> edge_costs(objectives_for(["car", "truck"]), EdgeFacts(12.5, {"car": 3}))
    {'distance': 12.5, 'car': 3.0, 'truck': 0.0}
    """
    return {o.name: o.cost(facts) for o in objectives}
