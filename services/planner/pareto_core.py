"""Compiled (numba) core of the exact multi-objective shortest path search.

Same algorithm and results as the reference :func:`services.planner.pareto.search_python` (LTMOA*,
Hernández et al., IJCAI 2023: lexicographic order on ``f = g + h``, lazy truncated-front dominance checks,
cheap checks at generation, no arc back to the parent's node), in two variants:

* **staircase** (three objectives, objectives 2 and 3 non-negative integers, default mode): the truncated
  front of a node is a 2-D staircase. It is kept as a dense array ``best[x] = min y`` over the expanded
  labels with ``g_x' <= x`` (a prefix minimum, so non-increasing in ``x``), where ``(x, y)`` are objectives
  2 and 3 in the order that gives the shorter arrays. A dominance check is then one array read, O(1),
  instead of the linear scans (or balanced trees) of the published algorithms; inserting a label lowers a
  run of entries and stops at the first one already low enough. The arrays are ragged (a node's array
  only reaches its largest expanded ``x``) and live in one growable pool. The goal's array doubles as the
  front of found solutions (``h(goal) = 0`` makes ``f = g`` there).
* **generic** (any number of objectives, float costs, all-paths mode): per-node contiguous, append-only
  fronts of truncated vectors in one growable pool, scanned linearly; vectors made redundant by a new
  one are compacted away.

Both use a binary heap in parallel arrays and keep only the expanded labels (node and parent), so paths
are rebuilt from parent pointers at the end; generated labels live only in the heap.

JIT: the first call in a fresh environment compiles (several seconds; see :func:`warm_up`). With
``cache=True`` the machine code is stored next to this file and later processes load it in well under
a second.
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
    "STAIRCASE_MAX_ENTRIES",
    "dijkstra_bounds",
    "search",
    "staircase_eligible",
    "warm_up",
]

_I32_MAX = np.int32(2**31 - 1)
# Staircase fronts store objective sums in int32 and pack (f2, f3) into one int64 key, so sums must stay
# below 2**31; this bound on an edge's cost keeps any loopless path's sum far below that for n <= 2**20.
_MAX_INT_EDGE_COST = 2**10
# Largest staircase pool (int32 entries) before the search gives up and the generic core takes over.
STAIRCASE_MAX_ENTRIES = 2**27

_OK, _OVERFLOW = 0, 1


@dataclass
class CoreRun:
    """What the compiled search returns to :func:`services.planner.pareto.pareto_paths`.

    ``solutions`` are ``(cost, dense node list)`` in lexicographic cost order; ``search_s`` is the search
    plus path rebuilding inside numba (no heuristic, no conversion to Python lists); ``kind`` is
    ``"compiled-staircase"`` or ``"compiled-generic"``.
    """

    solutions: list[tuple[tuple[float, ...], list[int]]]
    labels_expanded: int
    heuristic_s: float
    search_s: float
    kind: str


# ---------------------------------------------------------------------- small array helpers
@njit(cache=True)
def _grown(a, need):
    """A copy of 1-D ``a`` with capacity >= ``need`` (doubling), first ``len(a)`` entries kept."""
    cap = max(a.shape[0], 1)
    while cap < need:
        cap *= 2
    b = np.empty(cap, a.dtype)
    b[: a.shape[0]] = a
    return b


@njit(cache=True)
def _grown_rows(a, need):
    """Like :func:`_grown` for a 2-D array, growing the first axis."""
    cap = max(a.shape[0], 1)
    while cap < need:
        cap *= 2
    b = np.empty((cap, a.shape[1]), a.dtype)
    b[: a.shape[0]] = a
    return b


# ---------------------------------------------------------------------- heuristic
@njit(cache=True)
def dijkstra_bounds(indptr, heads, costs, goal):
    """Per-objective Dijkstra distances to ``goal`` over the given (reverse) CSR arrays.

    Returns ``(n, k)`` float64 with ``inf`` where the goal cannot be reached. Binary heap with lazy
    deletion, one run per objective.
    """
    n = indptr.shape[0] - 1
    k = costs.shape[1]
    out = np.full((n, k), np.inf)
    hkey = np.empty(max(16, n), np.float64)
    hnode = np.empty(max(16, n), np.int32)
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
                    if size == hkey.shape[0]:
                        hkey = _grown(hkey, size + 1)
                        hnode = _grown(hnode, size + 1)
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
@njit(cache=True)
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
@njit(cache=True)
def _stair_insert(pool, off, cap, used, v, x, y):
    """Insert point ``(x, y)`` into node ``v``'s staircase; returns the (possibly regrown) pool and used."""
    c = cap[v]
    if x >= c:
        newcap = max(8, 2 * c)
        while newcap <= x:
            newcap *= 2
        if used + newcap > pool.shape[0]:
            pool = _grown(pool, used + newcap)
        start = used
        used += newcap
        fill = _I32_MAX
        if c > 0:
            old = off[v]
            for j in range(c):
                pool[start + j] = pool[old + j]
            fill = pool[old + c - 1]
        for j in range(c, newcap):
            pool[start + j] = fill
        off[v] = start
        cap[v] = newcap
        c = newcap
    base = off[v]
    for j in range(x, c):
        if pool[base + j] <= y:
            break
        pool[base + j] = y
    return pool, used


@njit(cache=True)
def _search_staircase(indptr, heads, c1, c2, c3, h1, h2, h3, start, goal, max_solutions, swap, max_entries):
    """LTMOA* with dense staircase fronts; see the module docstring.

    ``c2``/``c3``/``h2``/``h3`` are int64; ``swap`` makes objective 3 the staircase index. Returns
    ``(status, enode, epar, nexp, sol_labels, sol_cost, nsol)``; status 1 means the staircase pool would
    exceed ``max_entries`` and the caller must use the generic core.
    """
    n = indptr.shape[0] - 1
    # Staircase pool: node v's array is pool[off[v] : off[v] + cap[v]].
    off = np.zeros(n, np.int64)
    cap = np.zeros(n, np.int64)
    pool = np.empty(max(1024, 8 * n), np.int32)
    used = 0
    # Expanded labels (for parent pointers) and solutions.
    enode = np.empty(1 << 16, np.int32)
    epar = np.empty(1 << 16, np.int32)
    nexp = 0
    sol_labels = np.empty(256, np.int32)
    sol_cost = np.empty((256, 3), np.float64)
    nsol = 0
    # Heap of generated labels: key (f1, f2 << 32 | f3), then g1, node, parent label.
    hcap = 1 << 16
    hk1 = np.empty(hcap, np.float64)
    hk2 = np.empty(hcap, np.int64)
    hg1 = np.empty(hcap, np.float64)
    hnd = np.empty(hcap, np.int32)
    hpr = np.empty(hcap, np.int32)
    hk1[0] = h1[start]
    hk2[0] = (h2[start] << 32) | h3[start]
    hg1[0] = 0.0
    hnd[0] = start
    hpr[0] = -1
    size = 1
    mask = np.int64(0xFFFFFFFF)
    while size > 0:
        f1 = hk1[0]
        key2 = hk2[0]
        g1 = hg1[0]
        v = hnd[0]
        par = hpr[0]
        size -= 1
        if size > 0:
            lk1 = hk1[size]
            lk2 = hk2[size]
            j = 0
            while True:
                c = 2 * j + 1
                if c >= size:
                    break
                if c + 1 < size and (hk1[c + 1] < hk1[c] or (hk1[c + 1] == hk1[c] and hk2[c + 1] < hk2[c])):
                    c += 1
                if hk1[c] > lk1 or (hk1[c] == lk1 and hk2[c] >= lk2):
                    break
                hk1[j] = hk1[c]
                hk2[j] = hk2[c]
                hg1[j] = hg1[c]
                hnd[j] = hnd[c]
                hpr[j] = hpr[c]
                j = c
            hk1[j] = lk1
            hk2[j] = lk2
            hg1[j] = hg1[size]
            hnd[j] = hnd[size]
            hpr[j] = hpr[size]
        f2 = key2 >> 32
        f3 = key2 & mask
        g2 = f2 - h2[v]
        g3 = f3 - h3[v]
        if swap:
            fx, fy, gx, gy = f3, f2, g3, g2
        else:
            fx, fy, gx, gy = f2, f3, g2, g3
        # Lazy checks at extraction: against the solutions (goal's staircase, with f) and node v (with g).
        cg = cap[goal]
        if cg > 0 and pool[off[goal] + min(fx, cg - 1)] <= fy:
            continue
        cv = cap[v]
        if cv > 0 and pool[off[v] + min(gx, cv - 1)] <= gy:
            continue
        if nexp == enode.shape[0]:
            enode = _grown(enode, nexp + 1)
            epar = _grown(epar, nexp + 1)
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        if gx >= cap[v] and used + 2 * gx + 16 > max_entries:
            return _OVERFLOW, enode, epar, nexp, sol_labels, sol_cost, nsol
        pool, used = _stair_insert(pool, off, cap, used, v, gx, gy)
        if v == goal:
            if nsol == sol_labels.shape[0]:
                sol_labels = _grown(sol_labels, nsol + 1)
                sol_cost = _grown_rows(sol_cost, nsol + 1)
            sol_labels[nsol] = label
            sol_cost[nsol, 0] = g1
            sol_cost[nsol, 1] = g2
            sol_cost[nsol, 2] = g3
            nsol += 1
            if max_solutions >= 0 and nsol >= max_solutions:
                break
            continue  # going on from the goal would only make paths that revisit it
        pnode = enode[par] if par >= 0 else -1
        cg = cap[goal]
        gbase = off[goal]
        for a in range(indptr[v], indptr[v + 1]):
            w = heads[a]
            hw1 = h1[w]
            if w == pnode or hw1 == np.inf:
                continue
            ng2 = g2 + c2[a]
            ng3 = g3 + c3[a]
            nf2 = ng2 + h2[w]
            nf3 = ng3 + h3[w]
            if swap:
                nfx, nfy, ngx, ngy = nf3, nf2, ng3, ng2
            else:
                nfx, nfy, ngx, ngy = nf2, nf3, ng2, ng3
            # Cheap checks at generation (O(1) each).
            if cg > 0 and pool[gbase + min(nfx, cg - 1)] <= nfy:
                continue
            cw = cap[w]
            if cw > 0 and pool[off[w] + min(ngx, cw - 1)] <= ngy:
                continue
            ng1 = g1 + c1[a]
            nf1 = ng1 + hw1
            nk2 = (nf2 << 32) | nf3
            if size == hk1.shape[0]:
                hk1 = _grown(hk1, size + 1)
                hk2 = _grown(hk2, size + 1)
                hg1 = _grown(hg1, size + 1)
                hnd = _grown(hnd, size + 1)
                hpr = _grown(hpr, size + 1)
            j = size
            size += 1
            while j > 0:
                p = (j - 1) >> 1
                if hk1[p] < nf1 or (hk1[p] == nf1 and hk2[p] <= nk2):
                    break
                hk1[j] = hk1[p]
                hk2[j] = hk2[p]
                hg1[j] = hg1[p]
                hnd[j] = hnd[p]
                hpr[j] = hpr[p]
                j = p
            hk1[j] = nf1
            hk2[j] = nk2
            hg1[j] = ng1
            hnd[j] = w
            hpr[j] = label
    return _OK, enode, epar, nexp, sol_labels, sol_cost, nsol


# ---------------------------------------------------------------------- generic core
@njit(cache=True)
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


@njit(cache=True)
def _front_insert(fpool, foff, flen, fcap, used, v, x, cut, prune):
    """Append ``x[cut:]`` to node ``v``'s front (``prune``: drop vectors it weakly dominates first)."""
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
        if used + newcap > fpool.shape[0]:
            fpool = _grown_rows(fpool, used + newcap)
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
    return fpool, used


@njit(cache=True)
def _lex_less(fa, fb, k):
    for i in range(k):
        if fa[i] != fb[i]:
            return fa[i] < fb[i]
    return False


@njit(cache=True)
def _on_path(enode, epar, label, w):
    while label >= 0:
        if enode[label] == w:
            return True
        label = epar[label]
    return False


@njit(cache=True)
def _search_generic(indptr, heads, costs, h, start, goal, max_solutions, all_paths):
    """LTMOA* with linear-scan fronts for any ``k``; ``all_paths`` keeps labels with equal costs.

    Returns ``(enode, epar, nexp, sol_labels, sol_cost, nsol)``.
    """
    n = indptr.shape[0] - 1
    k = costs.shape[1]
    cut = 0 if all_paths else 1
    d = k - cut
    strict = all_paths
    prune = not all_paths
    foff = np.zeros(n, np.int64)
    flen = np.zeros(n, np.int64)
    fcap = np.zeros(n, np.int64)
    fpool = np.empty((max(64, 4 * n), max(d, 1)), np.float64)
    fused = 0
    enode = np.empty(1 << 12, np.int32)
    epar = np.empty(1 << 12, np.int32)
    nexp = 0
    sol_labels = np.empty(64, np.int32)
    sol_cost = np.empty((64, k), np.float64)
    nsol = 0
    # Generated labels live in slots (recycled through a free list); the heap orders slot ids by f.
    scap = 1 << 12
    sf = np.empty((scap, k), np.float64)
    sg = np.empty((scap, k), np.float64)
    snd = np.empty(scap, np.int32)
    spr = np.empty(scap, np.int32)
    free = np.empty(scap, np.int32)
    nfree = 0
    nslots = 0
    heap = np.empty(scap, np.int32)
    size = 0
    gnew = np.empty(k, np.float64)
    fnew = np.empty(k, np.float64)
    g = np.empty(k, np.float64)
    f = np.empty(k, np.float64)

    # the start label
    sf[0] = h[start]
    sg[0] = 0.0
    snd[0] = start
    spr[0] = -1
    nslots = 1
    heap[0] = 0
    size = 1
    while size > 0:
        slot = heap[0]
        size -= 1
        if size > 0:
            last = heap[size]
            j = 0
            while True:
                c = 2 * j + 1
                if c >= size:
                    break
                if c + 1 < size and _lex_less(sf[heap[c + 1]], sf[heap[c]], k):
                    c += 1
                if not _lex_less(sf[heap[c]], sf[last], k):
                    break
                heap[j] = heap[c]
                j = c
            heap[j] = last
        for i in range(k):
            f[i] = sf[slot, i]
            g[i] = sg[slot, i]
        v = snd[slot]
        par = spr[slot]
        free[nfree] = slot
        nfree += 1
        if _front_dominates(fpool, foff, flen, goal, f, cut, strict):
            continue
        if _front_dominates(fpool, foff, flen, v, g, cut, strict):
            continue
        if nexp == enode.shape[0]:
            enode = _grown(enode, nexp + 1)
            epar = _grown(epar, nexp + 1)
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        fpool, fused = _front_insert(fpool, foff, flen, fcap, fused, v, g, cut, prune)
        if v == goal:
            if nsol == sol_labels.shape[0]:
                sol_labels = _grown(sol_labels, nsol + 1)
                sol_cost = _grown_rows(sol_cost, nsol + 1)
            sol_labels[nsol] = label
            sol_cost[nsol] = g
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
            if _front_dominates(fpool, foff, flen, goal, fnew, cut, strict):
                continue
            if _front_dominates(fpool, foff, flen, w, gnew, cut, strict):
                continue
            if all_paths and _on_path(enode, epar, label, w):
                continue
            if nfree > 0:
                nfree -= 1
                s = free[nfree]
            else:
                if nslots == sf.shape[0]:
                    sf = _grown_rows(sf, nslots + 1)
                    sg = _grown_rows(sg, nslots + 1)
                    snd = _grown(snd, nslots + 1)
                    spr = _grown(spr, nslots + 1)
                    free = _grown(free, nslots + 1)
                    heap = _grown(heap, nslots + 1)
                s = nslots
                nslots += 1
            for i in range(k):
                sf[s, i] = fnew[i]
                sg[s, i] = gnew[i]
            snd[s] = w
            spr[s] = label
            j = size
            size += 1
            while j > 0:
                p = (j - 1) >> 1
                if not _lex_less(sf[s], sf[heap[p]], k):
                    break
                heap[j] = heap[p]
                j = p
            heap[j] = s
    return enode, epar, nexp, sol_labels, sol_cost, nsol


# ---------------------------------------------------------------------- Python-facing wrapper
def staircase_eligible(graph: CostGraph) -> bool:
    """Whether the staircase core applies: 3 objectives, objectives 2 and 3 small non-negative integers."""
    if graph.num_objectives != 3 or graph.num_nodes >= 2**20:
        return False
    tail = graph.edge_costs[:, 1:]
    return bool(np.all(tail == np.floor(tail)) and (tail.size == 0 or tail.max() <= _MAX_INT_EDGE_COST))


def search(
    graph: CostGraph,
    start: int,
    goal: int,
    *,
    all_paths: bool = False,
    max_solutions: int = -1,
    h: np.ndarray | None = None,
    variant: str = "auto",
) -> CoreRun:
    """Run the compiled search between dense nodes ``start != goal``.

    Args:
        graph: the graph.
        start, goal: dense indices.
        all_paths: keep every path with an efficient cost (generic core only).
        max_solutions: stop after this many solutions; ``-1`` for all.
        h: precomputed :func:`dijkstra_bounds` for ``goal`` (computed here when None).
        variant: ``"auto"`` (staircase when :func:`staircase_eligible` and not ``all_paths``),
            ``"staircase"`` or ``"generic"``.

    Returns:
        A :class:`CoreRun`.

    Raises:
        ValueError: unknown ``variant``, or ``"staircase"`` requested where it does not apply.
    """
    if variant not in ("auto", "staircase", "generic"):
        raise ValueError(f"variant must be 'auto', 'staircase' or 'generic', got {variant!r}")
    eligible = staircase_eligible(graph) and not all_paths
    if variant == "staircase" and not eligible:
        raise ValueError("the staircase core needs 3 objectives, integer objectives 2-3 and default mode")
    t0 = time.perf_counter()
    if h is None:
        h = dijkstra_bounds(graph.rev_indptr, graph.rev_heads, graph.rev_costs, goal)
    heuristic_s = time.perf_counter() - t0
    if math.isinf(h[start, 0]):
        return CoreRun([], 0, heuristic_s, 0.0, "compiled")
    t1 = time.perf_counter()
    result = None
    kind = "compiled-generic"
    if eligible and variant != "generic":
        result = _run_staircase(graph, start, goal, h, max_solutions)
        kind = "compiled-staircase"
    if result is None:
        kind = "compiled-generic"
        out = _search_generic(graph.indptr, graph.heads, graph.costs, h, start, goal, max_solutions,
                              all_paths)
        enode, epar, nexp, sol_labels, sol_cost, nsol = out
        flat, offsets = _rebuild_paths(enode, epar, sol_labels, nsol)
        result = (nexp, sol_cost[:nsol], flat, offsets)
    nexp, sol_cost, flat, offsets = result
    search_s = time.perf_counter() - t1
    flat_list = flat.tolist()
    bounds = offsets.tolist()
    solutions = [
        (tuple(row), flat_list[bounds[i]: bounds[i + 1]]) for i, row in enumerate(sol_cost.tolist())
    ]
    return CoreRun(solutions, int(nexp), heuristic_s, search_s, kind)


def _run_staircase(
    graph: CostGraph, start: int, goal: int, h: np.ndarray, max_solutions: int
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray] | None:
    costs = graph.costs
    c1 = np.ascontiguousarray(costs[:, 0])
    c2 = costs[:, 1].astype(np.int64)
    c3 = costs[:, 2].astype(np.int64)
    finite = np.isfinite(h[:, 0])
    hi = np.where(finite[:, None], h, 0.0)
    h1 = np.ascontiguousarray(h[:, 0])
    h2 = hi[:, 1].astype(np.int64)
    h3 = hi[:, 2].astype(np.int64)
    # Index the staircase by the objective with the smaller spread: shorter arrays, shorter inserts.
    swap = bool(c3.sum() < c2.sum())
    out = _search_staircase(graph.indptr, graph.heads, c1, c2, c3, h1, h2, h3, start, goal, max_solutions,
                            swap, STAIRCASE_MAX_ENTRIES)
    status, enode, epar, nexp, sol_labels, sol_cost, nsol = out
    if status != _OK:
        return None
    flat, offsets = _rebuild_paths(enode, epar, sol_labels, nsol)
    return nexp, sol_cost[:nsol], flat, offsets


def warm_up() -> float:
    """Compile (or load from the cache) every numba function on a tiny graph; returns seconds taken."""
    t0 = time.perf_counter()
    edges = [(1, 2, (1.0, 1.0, 0.0)), (2, 3, (1.0, 0.0, 1.0)), (1, 3, (3.0, 0.0, 0.0)), (3, 4, (1.0, 1.0, 1.0))]
    graph = CostGraph.from_edges(edges, 3)
    search(graph, 0, 3)
    search(graph, 0, 3, variant="generic")
    search(graph, 0, 3, all_paths=True)
    return time.perf_counter() - t0
