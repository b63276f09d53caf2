"""Fragments: which vehicles' maps are merged, decided by pairwise consistency of their verified loops.

Until two vehicles have met, each one's map is a fragment of its own; each is still plannable alone. Two
fragments join when their inter-vehicle loops hold a *consistent set* of at least ``min_loops`` members
(pairwise consistency maximisation, as in Swarm-SLAM and Kimera-Multi's PCM stage): loops i and j between
vehicles A and B agree when the cycle

    a_i --(A's own map)--> a_j --(loop j)--> b_j --(B's own map)--> b_i --(loop i, backwards)--> a_i

closes within ``trans_m + trans_per_m * (path length of the two map legs)`` and ``rot_deg``: each vehicle's
map drifts a few percent of the distance, the loops themselves are good to decimetres. The consistent set is
the maximum clique of the agreement graph (exact, Bron-Kerbosch with a pivot; at most ``max_loops`` loops per
pair, the ones with most inliers).

Why a set, and not the first verified loop: one false match that the owner's geometry check passed (a
repeated facade) would glue two maps together for good. A wrong loop agrees with no other, so it stays
outside the clique; the robust back end (merged_graph.py) then weighs every loop again.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.fleet.verification import InterLoop
from shared.keyframe_id import label_of

PoseOf = Callable[[int], np.ndarray]  # fleet keyframe id -> 4x4 pose in its own vehicle's frame


@dataclass(frozen=True)
class ConsistencyConfig:
    trans_m: float = 2.0
    trans_per_m: float = 0.05
    rot_deg: float = 5.0
    min_loops: int = 3  # verified, mutually consistent loops before two fragments merge
    max_loops: int = 40  # per vehicle pair (the clique search is exponential in the worst case)


def oriented(loop: InterLoop) -> InterLoop:
    """``loop`` with ``a`` on the vehicle whose label sorts first (so that two loops of a pair compare)."""
    if str(label_of(loop.a)) <= str(label_of(loop.b)):
        return loop
    return InterLoop(loop.b, loop.a, np.linalg.inv(loop.T_a_b), loop.inliers)


def agree(first: InterLoop, second: InterLoop, pose_of: PoseOf, config: ConsistencyConfig) -> bool:
    """Whether two oriented loops between the same two vehicles close their cycle (module docstring)."""
    T_a1_a2 = np.linalg.inv(pose_of(first.a)) @ pose_of(second.a)
    T_b2_b1 = np.linalg.inv(pose_of(second.b)) @ pose_of(first.b)
    cycle = np.linalg.inv(first.T_a_b) @ T_a1_a2 @ second.T_a_b @ T_b2_b1
    path = float(np.linalg.norm(T_a1_a2[:3, 3]) + np.linalg.norm(T_b2_b1[:3, 3]))
    cos = np.clip((np.trace(cycle[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return (float(np.linalg.norm(cycle[:3, 3])) <= config.trans_m + config.trans_per_m * path
            and float(np.degrees(np.arccos(cos))) <= config.rot_deg)


def max_clique(neighbours: list[set[int]]) -> list[int]:
    """The largest clique of an undirected graph given as neighbour sets (Bron-Kerbosch, pivoting).

    >>> max_clique([{1, 2}, {0, 2}, {0, 1}, set()])
    [0, 1, 2]
    """
    best: list[int] = []

    def expand(r: list[int], p: set[int], x: set[int]) -> None:
        nonlocal best
        if not p and not x:
            if len(r) > len(best):
                best = sorted(r)
            return
        if len(r) + len(p) <= len(best):
            return
        pivot = max(p | x, key=lambda u: len(neighbours[u] & p))
        for v in list(p - neighbours[pivot]):
            expand(r + [v], p & neighbours[v], x & neighbours[v])
            p = p - {v}
            x = x | {v}

    expand([], set(range(len(neighbours))), set())
    return best


def consistent_set(loops: list[InterLoop], pose_of: PoseOf, config: ConsistencyConfig) -> list[InterLoop]:
    """The largest mutually agreeing subset of the loops between one pair of vehicles."""
    chosen = sorted((oriented(loop) for loop in loops), key=lambda lp: -lp.inliers)[: config.max_loops]
    neighbours = [set() for _ in chosen]
    for i in range(len(chosen)):
        for j in range(i + 1, len(chosen)):
            if agree(chosen[i], chosen[j], pose_of, config):
                neighbours[i].add(j)
                neighbours[j].add(i)
    return [chosen[i] for i in max_clique(neighbours)]


@dataclass(frozen=True)
class Fragments:
    """``root`` of each vehicle label (vehicles with one root are one merged map) and the consistent sets
    (per vehicle pair, oriented) that joined them."""

    root: dict[str, str]
    joins: dict[tuple[str, str], list[InterLoop]]

    def members(self, root: str) -> list[str]:
        return sorted(label for label, r in self.root.items() if r == root)

    def roots(self) -> list[str]:
        return sorted(set(self.root.values()))


def fragments(labels: list[str], loops: list[InterLoop], pose_of: PoseOf,
              config: ConsistencyConfig = ConsistencyConfig()) -> Fragments:
    """Group vehicles into fragments: pairs whose consistent set reaches ``min_loops`` join, biggest first."""
    by_pair: dict[tuple[str, str], list[InterLoop]] = {}
    for loop in map(oriented, loops):
        pair = (str(label_of(loop.a)), str(label_of(loop.b)))
        if pair[0] != pair[1]:
            by_pair.setdefault(pair, []).append(loop)
    sets = {pair: consistent_set(found, pose_of, config) for pair, found in by_pair.items()}
    root = {label: label for label in sorted(labels)}

    def find(label: str) -> str:
        while root[label] != label:
            label = root[label]
        return label

    joins: dict[tuple[str, str], list[InterLoop]] = {}
    for pair, members in sorted(sets.items(), key=lambda item: (-len(item[1]), item[0])):
        if len(members) < config.min_loops or pair[0] not in root or pair[1] not in root:
            continue
        first, second = find(pair[0]), find(pair[1])
        if first != second:
            root[max(first, second)] = min(first, second)
            joins[pair] = members
    return Fragments({label: find(label) for label in root}, joins)


__all__ = ["ConsistencyConfig", "Fragments", "agree", "consistent_set", "fragments", "max_clique", "oriented"]
