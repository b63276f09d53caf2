"""Compiled (numba) core of the exact multi-objective shortest path search.

Same results as the reference :func:`services.planner.pareto.search_python` (LTMOA*, Hernández et al.,
IJCAI 2023: per-objective Dijkstra lower bounds as a consistent heuristic, lazy truncated-front dominance
checks at extraction, cheap checks at generation, no arc back to the parent's node), in three variants
that :func:`search` picks from automatically:

* **buckets** (three objectives, all integer costs, default mode; the benchmark instances and any graph
  with integer distances): staircase fronts (below) plus a bucket queue on ``f1``. Labels leave the queue
  in non-decreasing ``f1`` (LIFO within one value), which keeps every truncated check sound; the only
  thing full lexicographic order added was that a solution is never dominated by a later one with the
  same ``c1``, and such solutions are now dropped when the later one arrives. Push and pop are O(1)
  without comparisons (a binary heap's branch mispredictions were half the time).
* **staircase** (three objectives, objectives 2 and 3 integers, objective 1 any float: KITTI distances):
  the truncated front of a node is a 2-D staircase, kept as a dense array ``best[x] = min y`` over the
  expanded labels with ``g_x' <= x`` (a prefix minimum, non-increasing in ``x``), where ``(x, y)`` are
  objectives 2 and 3 in the order that gives the shorter arrays. A dominance check is one array read,
  O(1), instead of the linear scans (or balanced trees) of the published algorithms; an insertion lowers a
  run of entries and stops at the first one already low enough. The arrays are ragged (a node's array
  only reaches its largest expanded ``x``) and live in one growable pool. The goal's array doubles as the
  front of found solutions (``h(goal) = 0`` makes ``f = g`` there). Queue: a 4-ary heap on
  ``(f1, f2, f3)`` whose entries are 32 contiguous bytes.
* **generic** (any number of objectives, float costs, all-paths mode): per-node contiguous, append-only
  fronts of truncated vectors in one growable pool, scanned linearly, redundant vectors compacted away;
  a binary heap of label slots ordered lexicographically by ``f``.

All keep only the expanded labels (node, parent) for path rebuilding by parent pointers; generated labels
live only in the queue. A staircase or bucket array that would grow past its limit makes :func:`search`
fall back to the next variant, so the answer is always exact.

The functions release the GIL (``nogil=True``), so a service can run a search in a worker thread and
keep its event loop responsive.

JIT: the first call in a fresh environment compiles all variants (about 25-45 s on the shared 2-core
machine; see :func:`warm_up`). With ``cache=True`` the machine code is stored in ``__pycache__`` next to
this file and later processes load it in about half a second.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

from services.planner.costgraph import CostGraph

__all__ = [
    "CoreRun",
    "BUCKETS_MAX",
    "STAIRCASE_MAX_ENTRIES",
    "VARIANTS",
    "buckets_eligible",
    "dijkstra_bounds",
    "search",
    "staircase_eligible",
    "warm_up",
]

_I32_MAX = np.int32(2**31 - 1)
# The staircase core packs (f2, f3) into one exact float64 (f2 * 2**26 + f3) and (node, parent) into
# another (node * 2**32 + parent + 1), so a loopless path's sum in objectives 2 and 3 must stay below
# 2**25 (f = g + h below 2**26) and the node count below 2**20.
_MAX_PATH_SUM = 2**25
_MAX_NODES = 2**20
# Largest staircase pool (int32 entries) before the search gives up and the generic core takes over.
STAIRCASE_MAX_ENTRIES = 2**27
# Largest bucket array (one int32 per integer value of f1) before the heap variant takes over.
BUCKETS_MAX = 2**24

# Status codes of the resumable cores: finished, a limit would be exceeded, arrays must grow first.
_DONE, _OVERFLOW, _GROW = 0, 1, 2


@dataclass
class CoreRun:
    """What the compiled search returns to :func:`services.planner.pareto.pareto_paths`.

    ``solutions`` are ``(cost, node list)`` (dense indices, or node ids with ``original_ids``) in
    lexicographic cost order; ``search_s`` is the search plus path rebuilding inside numba (no
    heuristic, no conversion to Python lists); ``kind`` is
    ``"compiled-buckets"``, ``"compiled-staircase"`` or ``"compiled-generic"``; ``stats`` = (labels
    pushed, labels dropped at extraction, most labels open at once).
    """

    solutions: list[tuple[tuple[float, ...], list[int]]]
    labels_expanded: int
    heuristic_s: float
    search_s: float
    kind: str
    stats: tuple[int, int, int] = (0, 0, 0)


# ---------------------------------------------------------------------- heuristic
@njit(cache=True, nogil=True)
def dijkstra_bounds(indptr, heads, costs, goal):
    """Per-objective Dijkstra distances to ``goal`` over the given (reverse) CSR arrays.

    Returns ``(n, k)`` float64 with ``inf`` where the goal cannot be reached. Binary heap with lazy
    deletion, one run per objective.
    """
    n = indptr.shape[0] - 1
    k = costs.shape[1]
    out = np.full((n, k), np.inf)
    # Lazy deletion pushes at most once per relaxed arc (plus the goal): the heap never needs to grow.
    hkey = np.empty(heads.shape[0] + 1, np.float64)
    hnode = np.empty(heads.shape[0] + 1, np.int32)
    dist = np.empty(n, np.float64)
    for i in range(k):
        dist[:] = np.inf
        dist[goal] = 0.0
        size = 1
        hkey[0] = 0.0
        hnode[0] = goal
        while size > 0:
            d = hkey[0]
            u = hnode[0]
            size -= 1
            if size > 0:  # move the last entry into the hole at the root and sift it down
                lk = hkey[size]
                ln = hnode[size]
                j = 0
                while True:
                    c = 2 * j + 1
                    if c >= size:
                        break
                    if c + 1 < size and hkey[c + 1] < hkey[c]:
                        c += 1
                    if hkey[c] >= lk:
                        break
                    hkey[j] = hkey[c]
                    hnode[j] = hnode[c]
                    j = c
                hkey[j] = lk
                hnode[j] = ln
            if d > dist[u]:
                continue
            for a in range(indptr[u], indptr[u + 1]):
                w = heads[a]
                nd = d + costs[a, i]
                if nd < dist[w]:
                    dist[w] = nd
                    j = size
                    size += 1
                    while j > 0:
                        p = (j - 1) >> 1
                        if hkey[p] <= nd:
                            break
                        hkey[j] = hkey[p]
                        hnode[j] = hnode[p]
                        j = p
                    hkey[j] = nd
                    hnode[j] = w
        out[:, i] = dist
    return out


# ---------------------------------------------------------------------- path rebuilding
@njit(cache=True, nogil=True)
def _rebuild_paths(enode, epar, sol_labels, nsol):
    """Flat node array and offsets of the paths ending at the first ``nsol`` solution labels."""
    total = 0
    for i in range(nsol):
        lab = sol_labels[i]
        while lab >= 0:
            total += 1
            lab = epar[lab]
    flat = np.empty(total, np.int32)
    offsets = np.empty(nsol + 1, np.int64)
    pos = 0
    for i in range(nsol):
        offsets[i] = pos
        length = 0
        lab = sol_labels[i]
        while lab >= 0:
            length += 1
            lab = epar[lab]
        lab = sol_labels[i]
        j = pos + length - 1
        while lab >= 0:
            flat[j] = enode[lab]
            j -= 1
            lab = epar[lab]
        pos += length
    offsets[nsol] = pos
    return flat, offsets


# ---------------------------------------------------------------------- staircase core
# Layout of the int64 ``state`` array through which the bucket core is resumed after its arrays grew.
(_S_USED, _S_NEXP, _S_NSOL, _S_NALIVE, _S_NPUSH, _S_NDROP, _S_MAXOPEN, _S_FREE, _S_NSLOTS, _S_NOPEN, _S_CUR,
 _S_STOP, _S_NEED_POOL, _S_NEED_SLOTS) = range(14)


@njit(cache=True, nogil=True, inline="always")
def _stair_insert_fixed(pool, meta, used, v, x, y):
    """Insert point ``(x, y)`` into node ``v``'s staircase ``pool[meta[v,0] : meta[v,0] + meta[v,1]]``.

    Entry ``j`` holds the least ``y`` over the points with ``x' <= j`` (entries past the end repeat the
    last one). A point beyond the end regrows the node's array at the end of the pool (doubling), copying
    the old entries; the caller guarantees the pool has room. Returns the new fill level ``used``.
    """
    c = meta[v, 1]
    if x >= c:
        newcap = max(8, 2 * c)
        while newcap <= x:
            newcap *= 2
        start = used
        used += newcap
        fill = _I32_MAX
        if c > 0:
            old = meta[v, 0]
            for j in range(c):
                pool[start + j] = pool[old + j]
            fill = pool[old + c - 1]
        for j in range(c, newcap):
            pool[start + j] = fill
        meta[v, 0] = start
        meta[v, 1] = newcap
        c = newcap
    base = meta[v, 0]
    for j in range(x, c):
        if pool[base + j] <= y:
            break
        pool[base + j] = y
    return used


@njit(cache=True, nogil=True)
def _search_staircase_buckets(indptr, arcs, node_h, goal, base, max_solutions, max_entries, meta, pool,
                              enode, epar, sol_labels, sol_cost, alive, slots, bucket, state):
    """Staircase LTMOA* with a bucket queue on integer ``f1``; all inputs int64 (see the module docstring).

    ``arcs[a] = (head, c1, cx, cy)`` and ``node_h[v] = (h1, hx, hy)`` (``h1 = -1``: goal unreachable
    from ``v``), where ``x`` is the staircase index objective and ``y`` the other one (objectives 2 and 3
    in either order; the caller maps back).

    Labels are popped in non-decreasing ``f1`` (LIFO within a bucket) instead of full lexicographic
    order. Every truncated check stays sound (an earlier label at a node, or an earlier solution, has
    ``g1``/cost no larger), but a solution can now be dominated by a later one with the *same* ``c1``;
    those are marked dead in ``alive`` when the later one arrives. Push and pop are O(1) without
    comparisons. ``bucket`` is circular (its length, a power of two, exceeds the largest increase of
    ``f1`` along an arc, so open labels never wrap onto each other).

    The arrays are never reallocated in here: numba would then reference-count them on every use
    (atomic operations that took half the time). Before taking a label that might not fit, the function
    stores its counters in ``state``, the sizes it needs in ``state[_S_NEED_*]``, and returns ``_GROW``;
    the caller grows the arrays and calls again. Returns ``_DONE`` or ``_OVERFLOW`` (the staircase pool
    would exceed ``max_entries``). Stats and counts stay in ``state``.
    """
    mask = bucket.shape[0] - 1
    used = state[_S_USED]
    nexp = state[_S_NEXP]
    nsol = state[_S_NSOL]
    nalive = state[_S_NALIVE]
    npush = state[_S_NPUSH]
    ndrop = state[_S_NDROP]
    maxopen = state[_S_MAXOPEN]
    free_head = state[_S_FREE]
    nslots = state[_S_NSLOTS]
    nopen = state[_S_NOPEN]
    cur = state[_S_CUR]
    stop_after = state[_S_STOP]  # with enough solutions, stop once f1 passes the last solution's c1
    status = _DONE
    while nopen > 0:
        while bucket[cur & mask] == -1:
            cur += 1
        e = bucket[cur & mask]
        f1 = base + cur
        if stop_after >= 0 and f1 > stop_after:
            break
        v = slots[e, 0]
        gx = np.int64(slots[e, 2])
        gy = np.int64(slots[e, 3])
        # Room for the worst case of this expansion: its label, a solution, its children, a regrown staircase.
        cv = meta[v, 1]
        need_pool = 0
        if gx >= cv:
            need_pool = max(8, 2 * cv)
            while need_pool <= gx:
                need_pool *= 2
            if used + need_pool > max_entries:
                status = _OVERFLOW
                break
        degree = indptr[v + 1] - indptr[v]
        if (nexp >= enode.shape[0] or nsol >= sol_labels.shape[0] or nslots + degree > slots.shape[0]
                or used + need_pool > pool.shape[0]):
            state[_S_NEED_POOL] = used + need_pool
            state[_S_NEED_SLOTS] = nslots + degree
            status = _GROW
            break
        bucket[cur & mask] = slots[e, 4]
        slots[e, 4] = free_head
        free_head = e
        nopen -= 1
        par = slots[e, 1]
        pnode = slots[e, 5]
        g1 = f1 - node_h[v, 0]
        fx = gx + node_h[v, 1]
        fy = gy + node_h[v, 2]
        # Lazy checks at extraction: the solutions (goal's staircase, with f), then node v (with g).
        cg = meta[goal, 1]
        if cg > 0 and pool[meta[goal, 0] + min(fx, cg - 1)] <= fy:
            ndrop += 1
            continue
        if cv > 0 and pool[meta[v, 0] + min(gx, cv - 1)] <= gy:
            ndrop += 1
            continue
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        used = _stair_insert_fixed(pool, meta, used, v, gx, gy)
        if v == goal:
            # Earlier solutions with the same c1 that this one dominates are no longer efficient.
            i = nsol - 1
            while i >= 0 and sol_cost[i, 0] == g1:
                if alive[i] and sol_cost[i, 1] >= gx and sol_cost[i, 2] >= gy:
                    alive[i] = False
                    nalive -= 1
                i -= 1
            sol_labels[nsol] = label
            sol_cost[nsol, 0] = g1
            sol_cost[nsol, 1] = gx
            sol_cost[nsol, 2] = gy
            alive[nsol] = True
            nsol += 1
            nalive += 1
            if max_solutions >= 0 and nalive >= max_solutions:
                stop_after = f1
            continue  # going on from the goal would only make paths that revisit it
        cg = meta[goal, 1]
        gbase = meta[goal, 0]
        for a in range(indptr[v], indptr[v + 1]):
            w = arcs[a, 0]
            hw1 = node_h[w, 0]
            if w == pnode or hw1 < 0:
                continue
            ngx = gx + arcs[a, 2]
            ngy = gy + arcs[a, 3]
            # Cheap checks at generation (O(1) each): solutions with f, node w with g.
            if cg > 0 and pool[gbase + min(ngx + node_h[w, 1], cg - 1)] <= ngy + node_h[w, 2]:
                continue
            cw = meta[w, 1]
            if cw > 0 and pool[meta[w, 0] + min(ngx, cw - 1)] <= ngy:
                continue
            b = (g1 + arcs[a, 1] + hw1 - base) & mask
            if free_head >= 0:
                s = free_head
                free_head = slots[s, 4]
            else:
                s = nslots
                nslots += 1
            slots[s, 0] = w
            slots[s, 1] = label
            slots[s, 2] = ngx
            slots[s, 3] = ngy
            slots[s, 4] = bucket[b]
            slots[s, 5] = v
            bucket[b] = s
            npush += 1
            nopen += 1
        maxopen = max(maxopen, nopen)
    state[_S_USED] = used
    state[_S_NEXP] = nexp
    state[_S_NSOL] = nsol
    state[_S_NALIVE] = nalive
    state[_S_NPUSH] = npush
    state[_S_NDROP] = ndrop
    state[_S_MAXOPEN] = maxopen
    state[_S_FREE] = free_head
    state[_S_NSLOTS] = nslots
    state[_S_NOPEN] = nopen
    state[_S_CUR] = cur
    state[_S_STOP] = stop_after
    return status


def _grow_to(array: np.ndarray, need: int) -> np.ndarray:
    """``array`` itself if its first axis holds ``need`` rows, else a copy doubled until it does."""
    size = max(array.shape[0], 1)
    if need <= size:
        return array
    while size < need:
        size *= 2
    grown = np.empty((size, *array.shape[1:]), array.dtype)
    grown[: array.shape[0]] = array
    return grown


def _run_buckets(
    graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, swap: bool
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, tuple[int, int, int]] | None:
    """Drive :func:`_search_staircase_buckets`, growing its arrays between calls; None on overflow."""
    costs = graph.costs
    finite = np.isfinite(h[:, 0])
    hi = np.where(finite[:, None], h, 0.0).astype(np.int64)
    h1 = np.where(finite, hi[:, 0], -1)  # -1 marks "goal unreachable from here"
    ix, iy = (2, 1) if swap else (1, 2)  # staircase order: the index objective x first
    arcs = np.stack([graph.heads.astype(np.int64), costs[:, 0].astype(np.int64),
                     costs[:, ix].astype(np.int64), costs[:, iy].astype(np.int64)], axis=1)
    node_h = np.ascontiguousarray(np.stack([h1, hi[:, ix], hi[:, iy]], axis=1))
    # Largest rise of f1 along an arc between nodes that reach the goal: open labels span at most this.
    tails = np.repeat(np.arange(graph.num_nodes), np.diff(graph.indptr))
    usable = finite[tails] & finite[graph.heads]
    rise = arcs[usable, 1] + h1[graph.heads[usable]] - h1[tails[usable]] if usable.any() else np.zeros(1)
    span = int(rise.max()) + 1 if len(rise) else 1
    if span > BUCKETS_MAX:
        return None
    n = graph.num_nodes
    meta = np.zeros((n, 2), np.int64)
    pool = np.empty(max(1024, 8 * n), np.int32)
    enode = np.empty(1 << 16, np.int32)
    epar = np.empty(1 << 16, np.int32)
    sol_labels = np.empty(256, np.int32)
    sol_cost = np.empty((256, 3), np.float64)
    alive = np.empty(256, np.bool_)
    slots = np.empty((1 << 14, 6), np.int32)
    bucket = np.full(1 << max(10, int(span - 1).bit_length()), -1, np.int32)
    slots[0] = (start, -1, 0, 0, -1, -1)
    bucket[0] = 0
    state = np.zeros(14, np.int64)
    state[[_S_FREE, _S_STOP]] = -1
    state[[_S_NSLOTS, _S_NOPEN, _S_MAXOPEN]] = 1
    base = int(h1[start])
    while True:
        status = _search_staircase_buckets(graph.indptr, arcs, node_h, goal, base, max_solutions,
                                           STAIRCASE_MAX_ENTRIES, meta, pool, enode, epar, sol_labels,
                                           sol_cost, alive, slots, bucket, state)
        if status != _GROW:
            break
        pool = _grow_to(pool, int(state[_S_NEED_POOL]))
        enode = _grow_to(enode, int(state[_S_NEXP]) + 1)
        epar = _grow_to(epar, int(state[_S_NEXP]) + 1)
        sol_labels = _grow_to(sol_labels, int(state[_S_NSOL]) + 1)
        sol_cost = _grow_to(sol_cost, int(state[_S_NSOL]) + 1)
        alive = _grow_to(alive, int(state[_S_NSOL]) + 1)
        slots = _grow_to(slots, int(state[_S_NEED_SLOTS]))
    if status == _OVERFLOW:
        return None
    nsol = int(state[_S_NSOL])
    keep = np.flatnonzero(alive[:nsol])
    sol_cost = sol_cost[keep]
    if swap:
        sol_cost = sol_cost[:, [0, 2, 1]]
    stats = (int(state[_S_NPUSH]), int(state[_S_NDROP]), int(state[_S_MAXOPEN]))
    return int(state[_S_NEXP]), enode, epar, sol_labels[keep], sol_cost, len(keep), stats


# Layout of the int64 ``state`` array of the resumable heap core.
(_H_USED, _H_NEXP, _H_NSOL, _H_NPUSH, _H_NDROP, _H_MAXOPEN, _H_SIZE, _H_NEED_POOL, _H_NEED_HEAP) = range(9)


@njit(cache=True, nogil=True)
def _search_staircase(indptr, arcs, c1, h1, node_h, goal, max_solutions, swap, max_entries, meta, pool,
                      enode, epar, sol_labels, sol_cost, heap, state):
    """Staircase LTMOA* with a lexicographic heap, for a float objective 1 (see the module docstring).

    ``arcs[a] = (head, cx, cy)`` int64 and ``node_h[v] = (hx, hy)`` int64 hold objectives 2 and 3 in
    staircase order (``swap``: objective 3 is the index ``x``); ``c1``/``h1`` are float64 (``h1 = inf``:
    goal unreachable). The 4-ary heap holds rows ``(f1, f2 * 2**26 + f3, g1, node * 2**32 + parent + 1)``:
    every field is stored exactly, an entry is 32 contiguous bytes and four children share two cache
    lines. Resumable like :func:`_search_staircase_buckets` (no array is reallocated in here; ``_GROW``
    asks the caller for room, counters live in ``state``). Returns ``_DONE``, ``_GROW`` or ``_OVERFLOW``.
    """
    shift = 67108864  # 2**26
    node_shift = 4294967296.0  # 2**32
    used = state[_H_USED]
    nexp = state[_H_NEXP]
    nsol = state[_H_NSOL]
    npush = state[_H_NPUSH]
    ndrop = state[_H_NDROP]
    maxopen = state[_H_MAXOPEN]
    size = state[_H_SIZE]
    status = _DONE
    while size > 0:
        key2 = np.int64(heap[0, 1])
        q = np.int64(heap[0, 3])
        v = q >> 32
        if swap:
            fx, fy = key2 & (shift - 1), key2 >> 26
        else:
            fx, fy = key2 >> 26, key2 & (shift - 1)
        gx = fx - node_h[v, 0]
        gy = fy - node_h[v, 1]
        cv = meta[v, 1]
        need_pool = 0
        if gx >= cv:
            need_pool = max(8, 2 * cv)
            while need_pool <= gx:
                need_pool *= 2
            if used + need_pool > max_entries:
                status = _OVERFLOW
                break
        degree = indptr[v + 1] - indptr[v]
        if (nexp >= enode.shape[0] or nsol >= sol_labels.shape[0] or size + degree > heap.shape[0]
                or used + need_pool > pool.shape[0]):
            state[_H_NEED_POOL] = used + need_pool
            state[_H_NEED_HEAP] = size + degree
            status = _GROW
            break
        g1 = heap[0, 2]
        par = (q & 0xFFFFFFFF) - 1
        size -= 1
        if size > 0:  # sift the last entry down from the root (hole technique)
            l0 = heap[size, 0]
            l1 = heap[size, 1]
            j = 0
            while True:
                c = 4 * j + 1
                if c >= size:
                    break
                b = c
                b0 = heap[c, 0]
                b1 = heap[c, 1]
                for e in range(c + 1, min(c + 4, size)):
                    e0 = heap[e, 0]
                    if e0 < b0 or (e0 == b0 and heap[e, 1] < b1):
                        b = e
                        b0 = e0
                        b1 = heap[e, 1]
                if b0 > l0 or (b0 == l0 and b1 >= l1):
                    break
                heap[j, 0] = b0
                heap[j, 1] = b1
                heap[j, 2] = heap[b, 2]
                heap[j, 3] = heap[b, 3]
                j = b
            heap[j, 0] = l0
            heap[j, 1] = l1
            heap[j, 2] = heap[size, 2]
            heap[j, 3] = heap[size, 3]
        # Lazy checks at extraction: against the solutions (goal's staircase, with f) and node v (with g).
        cg = meta[goal, 1]
        if cg > 0 and pool[meta[goal, 0] + min(fx, cg - 1)] <= fy:
            ndrop += 1
            continue
        if cv > 0 and pool[meta[v, 0] + min(gx, cv - 1)] <= gy:
            ndrop += 1
            continue
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        used = _stair_insert_fixed(pool, meta, used, v, gx, gy)
        if v == goal:
            sol_labels[nsol] = label
            sol_cost[nsol, 0] = g1
            sol_cost[nsol, 1] = gx
            sol_cost[nsol, 2] = gy
            nsol += 1
            if max_solutions >= 0 and nsol >= max_solutions:
                break
            continue  # going on from the goal would only make paths that revisit it
        pnode = enode[par] if par >= 0 else -1
        cg = meta[goal, 1]
        gbase = meta[goal, 0]
        payload = label + 1.0
        for a in range(indptr[v], indptr[v + 1]):
            w = arcs[a, 0]
            hw1 = h1[w]
            if w == pnode or hw1 == np.inf:
                continue
            ngx = gx + arcs[a, 1]
            ngy = gy + arcs[a, 2]
            nfx = ngx + node_h[w, 0]
            nfy = ngy + node_h[w, 1]
            # Cheap checks at generation (O(1) each).
            if cg > 0 and pool[gbase + min(nfx, cg - 1)] <= nfy:
                continue
            cw = meta[w, 1]
            if cw > 0 and pool[meta[w, 0] + min(ngx, cw - 1)] <= ngy:
                continue
            ng1 = g1 + c1[a]
            nf1 = ng1 + hw1
            nk2 = float(nfy * shift + nfx) if swap else float(nfx * shift + nfy)
            npush += 1
            j = size
            size += 1
            while j > 0:
                p = (j - 1) >> 2
                p0 = heap[p, 0]
                if p0 < nf1 or (p0 == nf1 and heap[p, 1] <= nk2):
                    break
                heap[j, 0] = p0
                heap[j, 1] = heap[p, 1]
                heap[j, 2] = heap[p, 2]
                heap[j, 3] = heap[p, 3]
                j = p
            heap[j, 0] = nf1
            heap[j, 1] = nk2
            heap[j, 2] = ng1
            heap[j, 3] = w * node_shift + payload
        maxopen = max(maxopen, size)
    state[_H_USED] = used
    state[_H_NEXP] = nexp
    state[_H_NSOL] = nsol
    state[_H_NPUSH] = npush
    state[_H_NDROP] = ndrop
    state[_H_MAXOPEN] = maxopen
    state[_H_SIZE] = size
    return status


def _run_heap(
    graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, swap: bool
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, tuple[int, int, int]] | None:
    """Drive :func:`_search_staircase`, growing its arrays between calls; None on overflow."""
    costs = graph.costs
    finite = np.isfinite(h[:, 0])
    hi = np.where(finite[:, None], h, 0.0).astype(np.int64)
    ix, iy = (2, 1) if swap else (1, 2)
    arcs = np.stack([graph.heads.astype(np.int64), costs[:, ix].astype(np.int64),
                     costs[:, iy].astype(np.int64)], axis=1)
    node_h = np.ascontiguousarray(np.stack([hi[:, ix], hi[:, iy]], axis=1))
    c1 = np.ascontiguousarray(costs[:, 0])
    h1 = np.ascontiguousarray(h[:, 0])
    n = graph.num_nodes
    meta = np.zeros((n, 2), np.int64)
    pool = np.empty(max(1024, 8 * n), np.int32)
    enode = np.empty(1 << 16, np.int32)
    epar = np.empty(1 << 16, np.int32)
    sol_labels = np.empty(256, np.int32)
    sol_cost = np.empty((256, 3), np.float64)
    heap = np.empty((1 << 14, 4), np.float64)
    key2 = hi[start, 1] * 2**26 + hi[start, 2]
    heap[0] = (h1[start], float(key2), 0.0, start * 2.0**32)
    state = np.zeros(9, np.int64)
    state[[_H_SIZE, _H_MAXOPEN]] = 1
    while True:
        status = _search_staircase(graph.indptr, arcs, c1, h1, node_h, goal, max_solutions, swap,
                                   STAIRCASE_MAX_ENTRIES, meta, pool, enode, epar, sol_labels, sol_cost,
                                   heap, state)
        if status != _GROW:
            break
        pool = _grow_to(pool, int(state[_H_NEED_POOL]))
        enode = _grow_to(enode, int(state[_H_NEXP]) + 1)
        epar = _grow_to(epar, int(state[_H_NEXP]) + 1)
        sol_labels = _grow_to(sol_labels, int(state[_H_NSOL]) + 1)
        sol_cost = _grow_to(sol_cost, int(state[_H_NSOL]) + 1)
        heap = _grow_to(heap, int(state[_H_NEED_HEAP]))
    if status == _OVERFLOW:
        return None
    nsol = int(state[_H_NSOL])
    sol_cost = sol_cost[:nsol]
    if swap:
        sol_cost = sol_cost[:, [0, 2, 1]]
    stats = (int(state[_H_NPUSH]), int(state[_H_NDROP]), int(state[_H_MAXOPEN]))
    return int(state[_H_NEXP]), enode, epar, sol_labels[:nsol], sol_cost, nsol, stats


# ---------------------------------------------------------------------- generic core
@njit(cache=True, nogil=True)
def _front_dominates(fpool, foff, flen, v, x, cut, strict):
    """Whether node ``v``'s front holds a vector <= ``x[cut:]`` (``strict``: also != it)."""
    d = x.shape[0] - cut
    base = foff[v]
    for e in range(flen[v]):
        row = base + e
        le = True
        same = True
        for i in range(d):
            t = fpool[row, i]
            xi = x[cut + i]
            if t > xi:
                le = False
                break
            if t != xi:
                same = False
        if le and not (strict and same):
            return True
    return False


@njit(cache=True, nogil=True, inline="always")
def _front_insert(fpool, foff, flen, fcap, used, v, x, cut, prune):
    """Append ``x[cut:]`` to node ``v``'s front (``prune``: drop vectors it weakly dominates first).

    A full front moves to the end of the pool with twice the room; the caller guarantees the pool has
    ``max(4, 2 * fcap[v])`` free rows. Returns the new fill level ``used``.
    """
    d = x.shape[0] - cut
    base = foff[v]
    count = flen[v]
    if prune:
        keep = 0
        for e in range(count):
            row = base + e
            dominated = True
            for i in range(d):
                if x[cut + i] > fpool[row, i]:
                    dominated = False
                    break
            if not dominated:
                if keep != e:
                    for i in range(d):
                        fpool[base + keep, i] = fpool[row, i]
                keep += 1
        count = keep
    if count == fcap[v]:
        newcap = max(4, 2 * fcap[v])
        for e in range(count):
            for i in range(d):
                fpool[used + e, i] = fpool[base + e, i]
        base = used
        foff[v] = used
        fcap[v] = newcap
        used += newcap
    for i in range(d):
        fpool[base + count, i] = x[cut + i]
    flen[v] = count + 1
    return used


@njit(cache=True, nogil=True, inline="always")
def _rows_less(a, i, j, k):
    """Whether row ``i`` of ``a`` is lexicographically smaller than row ``j`` (no views: no refcounts)."""
    for c in range(k):
        x = a[i, c]
        y = a[j, c]
        if x != y:
            return x < y
    return False


@njit(cache=True, nogil=True)
def _on_path(enode, epar, label, w):
    while label >= 0:
        if enode[label] == w:
            return True
        label = epar[label]
    return False


# Layout of the int64 ``state`` array of the resumable generic core.
(_G_FUSED, _G_NEXP, _G_NSOL, _G_NPUSH, _G_NDROP, _G_MAXOPEN, _G_SIZE, _G_NSLOTS, _G_NFREE, _G_NEED_FPOOL,
 _G_NEED_SLOTS) = range(11)


@njit(cache=True, nogil=True)
def _search_generic(indptr, heads, costs, h, goal, max_solutions, all_paths, foff, flen, fcap, fpool, enode,
                    epar, sol_labels, sol_cost, sf, sg, snd, spr, free, heap, g, f, gnew, fnew, state):
    """LTMOA* with linear-scan fronts for any ``k``; ``all_paths`` keeps labels with equal costs.

    Generated labels live in slots (``sf``/``sg`` rows of f and g, node ``snd``, parent label ``spr``)
    recycled through the ``free`` stack; ``heap`` is a binary heap of slot ids ordered lexicographically
    by f. Default mode keeps truncated vectors (objectives 2..k) in the fronts and prunes on weak
    dominance; all-paths mode keeps full vectors, prunes on strict dominance only and rejects a node
    already on the label's path. The goal's front is the solutions' front. ``g``, ``f``, ``gnew``,
    ``fnew`` are scratch vectors of length k. Resumable like :func:`_search_staircase_buckets`; returns
    ``_DONE`` or ``_GROW``.
    """
    k = costs.shape[1]
    cut = 0 if all_paths else 1
    fused = state[_G_FUSED]
    nexp = state[_G_NEXP]
    nsol = state[_G_NSOL]
    npush = state[_G_NPUSH]
    ndrop = state[_G_NDROP]
    maxopen = state[_G_MAXOPEN]
    size = state[_G_SIZE]
    nslots = state[_G_NSLOTS]
    nfree = state[_G_NFREE]
    status = _DONE
    while size > 0:
        slot = heap[0]
        v = snd[slot]
        need_f = max(4, 2 * fcap[v])
        degree = indptr[v + 1] - indptr[v]
        if (nexp >= enode.shape[0] or nsol >= sol_labels.shape[0] or nslots + degree > sf.shape[0]
                or fused + need_f > fpool.shape[0]):
            state[_G_NEED_FPOOL] = fused + need_f
            state[_G_NEED_SLOTS] = nslots + degree
            status = _GROW
            break
        size -= 1
        if size > 0:
            last = heap[size]
            j = 0
            while True:
                c = 2 * j + 1
                if c >= size:
                    break
                if c + 1 < size and _rows_less(sf, heap[c + 1], heap[c], k):
                    c += 1
                if not _rows_less(sf, heap[c], last, k):
                    break
                heap[j] = heap[c]
                j = c
            heap[j] = last
        for i in range(k):
            f[i] = sf[slot, i]
            g[i] = sg[slot, i]
        par = spr[slot]
        free[nfree] = slot
        nfree += 1
        if _front_dominates(fpool, foff, flen, goal, f, cut, all_paths) or _front_dominates(
            fpool, foff, flen, v, g, cut, all_paths
        ):
            ndrop += 1
            continue
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        fused = _front_insert(fpool, foff, flen, fcap, fused, v, g, cut, not all_paths)
        if v == goal:
            sol_labels[nsol] = label
            for i in range(k):
                sol_cost[nsol, i] = g[i]
            nsol += 1
            if max_solutions >= 0 and nsol >= max_solutions:
                break
            continue
        pnode = enode[par] if par >= 0 else -1
        for a in range(indptr[v], indptr[v + 1]):
            w = heads[a]
            if w == pnode or h[w, 0] == np.inf:
                continue
            for i in range(k):
                gnew[i] = g[i] + costs[a, i]
                fnew[i] = gnew[i] + h[w, i]
            if _front_dominates(fpool, foff, flen, goal, fnew, cut, all_paths):
                continue
            if _front_dominates(fpool, foff, flen, w, gnew, cut, all_paths):
                continue
            if all_paths and _on_path(enode, epar, label, w):
                continue
            if nfree > 0:
                nfree -= 1
                s = free[nfree]
            else:
                s = nslots
                nslots += 1
            for i in range(k):
                sf[s, i] = fnew[i]
                sg[s, i] = gnew[i]
            snd[s] = w
            spr[s] = label
            npush += 1
            j = size
            size += 1
            while j > 0:
                p = (j - 1) >> 1
                if not _rows_less(sf, s, heap[p], k):
                    break
                heap[j] = heap[p]
                j = p
            heap[j] = s
        maxopen = max(maxopen, size)
    state[_G_FUSED] = fused
    state[_G_NEXP] = nexp
    state[_G_NSOL] = nsol
    state[_G_NPUSH] = npush
    state[_G_NDROP] = ndrop
    state[_G_MAXOPEN] = maxopen
    state[_G_SIZE] = size
    state[_G_NSLOTS] = nslots
    state[_G_NFREE] = nfree
    return status


def _run_generic(
    graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, all_paths: bool
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, tuple[int, int, int]]:
    """Drive :func:`_search_generic`, growing its arrays between calls."""
    n, k = graph.num_nodes, graph.num_objectives
    d = max(k - (0 if all_paths else 1), 1)
    foff = np.zeros(n, np.int64)
    flen = np.zeros(n, np.int64)
    fcap = np.zeros(n, np.int64)
    fpool = np.empty((max(64, 4 * n), d), np.float64)
    enode = np.empty(1 << 12, np.int32)
    epar = np.empty(1 << 12, np.int32)
    sol_labels = np.empty(64, np.int32)
    sol_cost = np.empty((64, k), np.float64)
    slots = 1 << 12
    sf = np.empty((slots, k), np.float64)
    sg = np.empty((slots, k), np.float64)
    snd = np.empty(slots, np.int32)
    spr = np.empty(slots, np.int32)
    free = np.empty(slots, np.int32)
    heap = np.empty(slots, np.int32)
    sf[0] = h[start]
    sg[0] = 0.0
    snd[0] = start
    spr[0] = -1
    heap[0] = 0
    scratch = [np.empty(k, np.float64) for _ in range(4)]
    state = np.zeros(11, np.int64)
    state[[_G_SIZE, _G_NSLOTS, _G_MAXOPEN]] = 1
    while True:
        status = _search_generic(graph.indptr, graph.heads, graph.costs, h, goal, max_solutions, all_paths,
                                 foff, flen, fcap, fpool, enode, epar, sol_labels, sol_cost, sf, sg, snd,
                                 spr, free, heap, *scratch, state)
        if status != _GROW:
            break
        fpool = _grow_to(fpool, int(state[_G_NEED_FPOOL]))
        enode = _grow_to(enode, int(state[_G_NEXP]) + 1)
        epar = _grow_to(epar, int(state[_G_NEXP]) + 1)
        sol_labels = _grow_to(sol_labels, int(state[_G_NSOL]) + 1)
        sol_cost = _grow_to(sol_cost, int(state[_G_NSOL]) + 1)
        need = int(state[_G_NEED_SLOTS])
        sf, sg, snd, spr, free, heap = (_grow_to(a, need) for a in (sf, sg, snd, spr, free, heap))
    nsol = int(state[_G_NSOL])
    stats = (int(state[_G_NPUSH]), int(state[_G_NDROP]), int(state[_G_MAXOPEN]))
    return int(state[_G_NEXP]), enode, epar, sol_labels[:nsol], sol_cost[:nsol], nsol, stats


# ---------------------------------------------------------------------- Python-facing wrapper
VARIANTS = ("auto", "buckets", "staircase", "generic")


def staircase_eligible(graph: CostGraph) -> bool:
    """Whether the staircase cores apply: 3 objectives, objectives 2 and 3 small non-negative integers."""
    if graph.num_objectives != 3 or graph.num_nodes >= _MAX_NODES:
        return False
    tail = graph.edge_costs[:, 1:]
    if tail.size == 0:
        return True
    if not np.all(tail == np.floor(tail)):
        return False
    # A loopless path uses each edge at most once and has at most n - 1 edges.
    bound = np.minimum(tail.sum(axis=0), tail.max(axis=0) * max(graph.num_nodes - 1, 1))
    return bool(np.all(bound < _MAX_PATH_SUM))


def buckets_eligible(graph: CostGraph) -> bool:
    """Whether the bucket queue applies on top of the staircase: objective 1 integer-valued too."""
    c1 = graph.edge_costs[:, 0]
    return staircase_eligible(graph) and bool(np.all(c1 == np.floor(c1))) and float(c1.sum()) < 2**52


def search(
    graph: CostGraph,
    start: int,
    goal: int,
    *,
    all_paths: bool = False,
    max_solutions: int = -1,
    h: np.ndarray | None = None,
    variant: str = "auto",
    original_ids: bool = False,
) -> CoreRun:
    """Run the compiled search between dense nodes ``start != goal``.

    Args:
        graph: the graph.
        start, goal: dense indices.
        all_paths: keep every path with an efficient cost (generic core only).
        max_solutions: stop after this many solutions (the first in lexicographic order); ``-1`` for all.
        h: precomputed :func:`dijkstra_bounds` for ``goal`` (computed here when None).
        original_ids: give the paths in the graph's node ids instead of dense indices.
        variant: ``"buckets"`` (staircase fronts + bucket queue, integer costs), ``"staircase"``
            (staircase fronts + lexicographic heap, float objective 1), ``"generic"``, or ``"auto"``: the
            first that applies (:func:`buckets_eligible`, :func:`staircase_eligible`, not ``all_paths``).
            A staircase or bucket array that would grow too large falls back to the next variant.

    Returns:
        A :class:`CoreRun`.

    Raises:
        ValueError: unknown ``variant``, or one requested where it does not apply.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    can_stair = staircase_eligible(graph) and not all_paths
    can_bucket = can_stair and buckets_eligible(graph)
    if (variant == "staircase" and not can_stair) or (variant == "buckets" and not can_bucket):
        raise ValueError(f"the {variant!r} core needs 3 objectives, integer objectives 2-3 (and 1 for "
                         "'buckets') and all_paths=False")
    t0 = time.perf_counter()
    if h is None:
        h = dijkstra_bounds(graph.rev_indptr, graph.rev_heads, graph.rev_costs, goal)
    heuristic_s = time.perf_counter() - t0
    if math.isinf(h[start, 0]):
        return CoreRun([], 0, heuristic_s, 0.0, "compiled", (0, 0, 0))
    t1 = time.perf_counter()
    result = None
    if variant in ("auto", "buckets") and can_bucket:
        result = _run_staircase(graph, start, goal, h, max_solutions, buckets=True)
    if result is None and variant in ("auto", "buckets", "staircase") and can_stair:
        result = _run_staircase(graph, start, goal, h, max_solutions, buckets=False)
    if result is None:
        nexp, enode, epar, sol_labels, sol_cost, nsol, stats = _run_generic(graph, start, goal, h,
                                                                            max_solutions, all_paths)
        flat, offsets = _rebuild_paths(enode, epar, sol_labels, nsol)
        result = ("compiled-generic", nexp, sol_cost, flat, offsets, stats)
    kind, nexp, sol_cost, flat, offsets, stats = result
    search_s = time.perf_counter() - t1
    flat_list = (graph.node_ids[flat] if original_ids else flat).tolist()
    bounds = offsets.tolist()
    solutions = [
        (tuple(row), flat_list[bounds[i]: bounds[i + 1]]) for i, row in enumerate(sol_cost.tolist())
    ]
    return CoreRun(solutions, int(nexp), heuristic_s, search_s, kind, tuple(int(x) for x in stats))


def _run_staircase(
    graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int, buckets: bool
) -> tuple[str, int, np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int]] | None:
    """Run a staircase core; None when its arrays would grow too large (the caller falls back)."""
    # Index the staircase by the objective with the smaller spread: shorter arrays, shorter inserts.
    swap = bool(graph.costs[:, 2].sum() < graph.costs[:, 1].sum())
    runner = _run_buckets if buckets else _run_heap
    result = runner(graph, start, goal, h, max_solutions, swap)
    if result is None:
        return None
    nexp, enode, epar, sol_labels, sol_cost, nsol, stats = result
    # Solutions of one c1 value can come out of the bucket queue in any order: sort lexicographically.
    order = np.lexsort(sol_cost.T[::-1])
    sol_labels = np.ascontiguousarray(sol_labels[order])
    flat, offsets = _rebuild_paths(enode, epar, sol_labels, nsol)
    kind = "compiled-buckets" if buckets else "compiled-staircase"
    return kind, nexp, sol_cost[order], flat, offsets, stats


def warm_up() -> float:
    """Compile (or load from the cache) every numba function on a tiny graph; returns seconds taken."""
    t0 = time.perf_counter()
    edges = [(1, 2, (1.0, 1.0, 0.0)), (2, 3, (1.0, 0.0, 1.0)), (1, 3, (3.0, 0.0, 0.0)),
             (3, 4, (1.0, 1.0, 1.0))]
    graph = CostGraph.from_edges(edges, 3)
    for variant in ("buckets", "staircase", "generic"):
        search(graph, 0, 3, variant=variant)
    search(graph, 0, 3, all_paths=True)
    return time.perf_counter() - t0
