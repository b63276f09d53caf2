"""The numba kernels of the compiled Pareto search (the Python side is :mod:`services.planner.search.compiled`).

Two kernels, one per kind of front (the method: ``docs/planner-search.md``):

* :func:`search_staircase`, three objectives with objectives 2 and 3 small integers. One skeleton,
  LTMOA* over dense 2-D staircase fronts. Its queue is picked by the type of objective 1: integer costs
  get a bucket queue on ``f1``, float costs a 4-ary lexicographic heap (both heaps of this module are
  :mod:`services.planner.search.heap`). The queue operations are small
  ``@overload`` specialisations (``_queue_*``) chosen at compile time from ``c1.dtype``; everything else
  (room checks, the lazy checks at extraction, the cheap checks at generation, the solutions) is written
  once.
* :func:`search_generic`, any number of objectives, float costs, all-paths mode. Linear-scan fronts of
  truncated vectors and a binary heap of (f, slot) rows.

Both are resumable and never reallocate an array (numba would then reference-count it on every use:
atomic operations that took half the time). Before taking a label that might not fit, a kernel stores its
counters in ``state`` (layout: :mod:`services.planner.search.abi`, shared by both) and the sizes it needs in
``state[S_NEED_POOL]``/``state[S_NEED_QUEUE]``, and returns :data:`GROW`; the caller grows the arrays and
calls again. All functions release the GIL (``nogil=True``) and are cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import overload

from services.planner.search.abi import (
    DONE,
    GROW,
    OVERFLOW,
    S_MAXOPEN,
    S_NALIVE,
    S_NDROP,
    S_NEED_POOL,
    S_NEED_QUEUE,
    S_NEXP,
    S_NPUSH,
    S_NSOL,
    S_Q0,
    S_Q1,
    S_Q2,
    S_Q3,
    S_Q4,
    S_STOP,
    S_USED,
)
from services.planner.search.heap import place, rise, sink

__all__ = ["DONE", "GROW", "OVERFLOW", "KERNELS", "dijkstra_bounds", "rebuild_paths", "search_generic",
           "search_staircase"]

# What the Python side calls (the ahead-of-time build exports exactly these).
KERNELS = ("dijkstra_bounds", "rebuild_paths", "search_staircase", "search_generic")

I32_MAX = np.int32(2**31 - 1)
_PACK = 67108864  # 2**26: the heap packs (f2, f3) into one exact float64, f2 * 2**26 + f3
_NODE_SHIFT = 4294967296.0  # 2**32: and (node, parent) into another, node * 2**32 + parent + 1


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
    # Rows (distance, node), binary, plus the scratch row of a push (services.planner.search.heap).
    hp = np.empty((heads.shape[0] + 2, 2), np.float64)
    s = hp.shape[0] - 1
    dist = np.empty(n, np.float64)
    for i in range(k):
        dist[:] = np.inf
        dist[goal] = 0.0
        size = 1
        hp[0, 0] = 0.0
        hp[0, 1] = goal
        while size > 0:
            d = hp[0, 0]
            u = np.int64(hp[0, 1])
            size -= 1
            hole = 0 if size > 0 else -1  # the last entry sinks from the root
            while hole >= 0:
                hole = sink(hp, hole, size, 1, 2, 2)
            if d > dist[u]:
                continue
            for a in range(indptr[u], indptr[u + 1]):
                w = heads[a]
                nd = d + costs[a, i]
                if nd < dist[w]:
                    dist[w] = nd
                    hp[s, 0] = nd
                    hp[s, 1] = w
                    j = size
                    while j > 0:
                        j = rise(hp, j, s, 1, 2, 2)
                    place(hp, -1 - j if j < 0 else j, s, 2)
                    size += 1
        out[:, i] = dist
    return out


# ---------------------------------------------------------------------- path rebuilding
@njit(cache=True, nogil=True)
def rebuild_paths(enode, epar, sol_labels, nsol):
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


# ---------------------------------------------------------------------- written once for both kernels
@njit(cache=True, nogil=True, inline="always")
def _load_counters(state):
    return (state[S_USED], state[S_NEXP], state[S_NSOL], state[S_NALIVE], state[S_NPUSH], state[S_NDROP],
            state[S_MAXOPEN], state[S_STOP])


@njit(cache=True, nogil=True, inline="always")
def _save_counters(state, used, nexp, nsol, nalive, npush, ndrop, maxopen, stop):
    state[S_USED] = used
    state[S_NEXP] = nexp
    state[S_NSOL] = nsol
    state[S_NALIVE] = nalive
    state[S_NPUSH] = npush
    state[S_NDROP] = ndrop
    state[S_MAXOPEN] = maxopen
    state[S_STOP] = stop


@njit(cache=True, nogil=True, inline="always")
def _out_of_room(nexp, label_cap, nsol, solution_cap, queue_need, queue_cap, pool_need, pool_cap):
    """Whether one more expansion (a label, a solution, its children, its front entries) might not fit.

    Scalars only, and no branches: an array handed to an inlined helper is reference-counted wherever
    the helper's body spans several basic blocks, which inside the search loop costs atomic operations.
    """
    return (nexp >= label_cap) | (nsol >= solution_cap) | (queue_need > queue_cap) | (pool_need > pool_cap)


@njit(cache=True, nogil=True, inline="always")
def _ask_for_room(state, pool_need, queue_need):
    """Record the sizes the caller must grow the arrays to before resuming."""
    state[S_NEED_POOL] = pool_need
    state[S_NEED_QUEUE] = queue_need


# ---------------------------------------------------------------------- staircase fronts
@njit(cache=True, nogil=True, inline="always")
def _stair_covers(pool, meta, v, x, y):
    """Whether node ``v``'s staircase holds a point ``<= (x, y)``: one array read.

    Entry ``j`` holds the least ``y`` over the points with ``x' <= j``; entries past the end repeat the
    last one.
    """
    c = meta[v, 1]
    # Branch-free (see _out_of_room): with c == 0 the read lands on some valid entry and is masked off.
    return (c > 0) & (pool[max(meta[v, 0] + min(x, c - 1), 0)] <= y)


@njit(cache=True, nogil=True, inline="always")
def _stair_regrow_size(c, x):
    """Length of node array (now ``c`` long) after inserting ``x``; ``0`` when it need not move."""
    if x < c:
        return 0
    newcap = max(8, 2 * c)
    while newcap <= x:
        newcap *= 2
    return newcap


@njit(cache=True, nogil=True, inline="always")
def _stair_insert(pool, meta, used, v, x, y):
    """Insert point ``(x, y)`` into node ``v``'s staircase ``pool[meta[v,0] : meta[v,0] + meta[v,1]]``.

    A point beyond the end regrows the node's array at the end of the pool (doubling), copying the old
    entries; the caller guarantees the pool has room. Returns the new fill level ``used``.
    """
    c = meta[v, 1]
    newcap = _stair_regrow_size(c, x)
    if newcap > 0:
        start = used
        used += newcap
        fill = I32_MAX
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


# ---------------------------------------------------------------------- the queues of the staircase kernel
# Queue state is a tuple ``qs`` of five int64 kept in registers (saved to state[S_Q0:S_Q0 + 5] on exit).
# Bucket queue (integer c1): qa = slots (S, 6) int32 rows (node, parent label, gx, gy, next slot, parent
# node), qb = circular buckets of slot lists, one per value of f1 - base; qs = (free slot list, slots
# used, open labels, current bucket, base = f1 of the start). Labels leave in non-decreasing f1, LIFO
# within a bucket; push and pop are O(1) without comparisons.
# Heap (float c1): qa = (S, 4) float64 rows (f1, f2 * 2**26 + f3, g1, node * 2**32 + parent + 1), a 4-ary
# heap in lexicographic (f1, f2, f3) order: 32 contiguous bytes per entry, four children in two cache
# lines; qb is unused; qs = (size, 0, 0, 0, 0).
def _queue_open(c1, qs):
    """Number of open labels."""


def _queue_fill(c1, qs):
    """Queue rows in use (the room check compares it with ``qa.shape[0]``)."""


def _queue_front(c1, h1, qa, qb, qs, node_h, swap, enode):
    """``(qs, entry, v, f1, g1, gx, gy, parent label, parent node or -1)`` of the next label, not yet removed."""


def _queue_remove(c1, qa, qb, qs, entry):
    """Take the front label out of the queue; returns ``(qs, hole)``: a hole >= 0 needs settling."""


def _queue_settle(c1, qa, qs, hole):
    """One step of restoring the queue's order after a removal; the next hole, or -1 when done."""


def _queue_push(c1, qa, qb, qs, swap, w, label, v, g1, gx, gy, fx, fy, f1):
    """Open a label at node ``w``; returns ``qs``."""


def _stop_value(c1, f1):
    """``f1`` as the bucket kernel's stop level (the heap stops at once and never reads it)."""


def _stops_at_once(c1):
    """Whether the search may stop as soon as enough solutions are found (lexicographic order)."""


def _reaches_goal(h1, w):
    """Whether node ``w`` can reach the goal (``h1`` is -1 for integer, ``inf`` for float bounds if not)."""


def _integer(c1) -> bool:
    return isinstance(c1.dtype, types.Integer)


@overload(_queue_open, inline="always")
def _ol_queue_open(c1, qs):
    if _integer(c1):
        return lambda c1, qs: qs[2]
    return lambda c1, qs: qs[0]


@overload(_queue_fill, inline="always")
def _ol_queue_fill(c1, qs):
    if _integer(c1):
        return lambda c1, qs: qs[1]
    return lambda c1, qs: qs[0] + 1  # the heap's entries and the scratch row of a push


@overload(_queue_front, inline="always")
def _ol_queue_front(c1, h1, qa, qb, qs, node_h, swap, enode):
    if _integer(c1):
        def buckets(c1, h1, qa, qb, qs, node_h, swap, enode):
            mask = qb.shape[0] - 1
            cur = qs[3]
            while qb[cur & mask] == -1:
                cur += 1
            e = np.int64(qb[cur & mask])
            v = qa[e, 0]
            f1 = qs[4] + cur
            gx = np.int64(qa[e, 2])
            gy = np.int64(qa[e, 3])
            return ((qs[0], qs[1], qs[2], cur, qs[4]), e, v, f1, f1 - h1[v], gx, gy, np.int64(qa[e, 1]),
                    np.int64(qa[e, 5]))
        return buckets

    def heap(c1, h1, qa, qb, qs, node_h, swap, enode):
        key2 = np.int64(qa[0, 1])
        v = np.int64(qa[0, 3]) >> 32
        if swap:
            fx, fy = key2 & (_PACK - 1), key2 >> 26
        else:
            fx, fy = key2 >> 26, key2 & (_PACK - 1)
        par = (np.int64(qa[0, 3]) & 0xFFFFFFFF) - 1
        parent_node = np.int64(enode[max(par, 0)])  # read unconditionally: straight-line code, see _out_of_room
        pnode = parent_node if par >= 0 else np.int64(-1)
        return qs, np.int64(0), v, qa[0, 0], qa[0, 2], fx - node_h[v, 0], fy - node_h[v, 1], par, pnode
    return heap


@overload(_queue_remove, inline="always")
def _ol_queue_remove(c1, qa, qb, qs, entry):
    if _integer(c1):
        def buckets(c1, qa, qb, qs, entry):
            mask = qb.shape[0] - 1
            qb[qs[3] & mask] = qa[entry, 4]
            qa[entry, 4] = qs[0]  # the slot goes onto the free list
            return (entry, qs[1], qs[2] - 1, qs[3], qs[4]), np.int64(-1)
        return buckets

    def heap(c1, qa, qb, qs, entry):
        size = qs[0] - 1
        # The last entry moves into the hole at the root and sinks (hole technique), one level per
        # _queue_settle call: the loop lives in the kernel, so no helper holds an array across a loop.
        return (size, qs[1], qs[2], qs[3], qs[4]), np.int64(0) if size > 0 else np.int64(-1)
    return heap


@overload(_queue_settle, inline="always")
def _ol_queue_settle(c1, qa, qs, hole):
    if _integer(c1):
        return lambda c1, qa, qs, hole: np.int64(-1)

    def heap(c1, qa, qs, hole):  # (f1, packed f2 f3) keys, 4-ary, rows of 4 (services.planner.search.heap)
        return sink(qa, hole, qs[0], 2, 4, 4)
    return heap


@overload(_queue_push, inline="always")
def _ol_queue_push(c1, qa, qb, qs, swap, w, label, v, g1, gx, gy, fx, fy, f1):
    if _integer(c1):
        def buckets(c1, qa, qb, qs, swap, w, label, v, g1, gx, gy, fx, fy, f1):
            b = (f1 - qs[4]) & (qb.shape[0] - 1)
            free_head, nslots = qs[0], qs[1]
            if free_head >= 0:
                s = free_head
                free_head = qa[s, 4]
            else:
                s = nslots
                nslots += 1
            qa[s, 0] = w
            qa[s, 1] = label
            qa[s, 2] = gx
            qa[s, 3] = gy
            qa[s, 4] = qb[b]
            qa[s, 5] = v
            qb[b] = s
            return (np.int64(free_head), nslots, qs[2] + 1, qs[3], qs[4])
        return buckets

    def heap(c1, qa, qb, qs, swap, w, label, v, g1, gx, gy, fx, fy, f1):
        key2 = float(fy * _PACK + fx) if swap else float(fx * _PACK + fy)
        s = qa.shape[0] - 1  # the scratch row (the room check counts it: _queue_fill)
        qa[s, 0] = f1
        qa[s, 1] = key2
        qa[s, 2] = g1
        qa[s, 3] = w * _NODE_SHIFT + (label + 1.0)
        j = qs[0]
        while j > 0:
            j = rise(qa, j, s, 2, 4, 4)
        place(qa, -1 - j if j < 0 else j, s, 4)
        return (qs[0] + 1, qs[1], qs[2], qs[3], qs[4])
    return heap


@overload(_stop_value, inline="always")
def _ol_stop_value(c1, f1):
    if _integer(c1):
        return lambda c1, f1: f1
    return lambda c1, f1: np.int64(0)


@overload(_stops_at_once, inline="always")
def _ol_stops_at_once(c1):
    at_once = not _integer(c1)
    return lambda c1: at_once


@overload(_reaches_goal, inline="always")
def _ol_reaches_goal(h1, w):
    if isinstance(h1.dtype, types.Integer):
        return lambda h1, w: h1[w] >= 0
    return lambda h1, w: h1[w] != np.inf


# ---------------------------------------------------------------------- the staircase kernel
@njit(cache=True, nogil=True)
def search_staircase(indptr, arcs, c1, h1, node_h, goal, max_solutions, max_entries, swap, qb, meta, pool,
                     enode, epar, sol_labels, sol_cost, alive, qa, state):
    """Staircase LTMOA* (one skeleton; the queue follows from ``c1.dtype``, see the queue notes above).

    ``arcs[a] = (head, cx, cy)`` int64 and ``node_h[v] = (hx, hy)`` int64 hold objectives 2 and 3 in
    staircase order (``x`` indexes the staircase: objective 3 when ``swap``); ``c1``/``h1`` are the
    objective-1 arc costs and bounds (int64 with ``h1 = -1``, or float64 with ``h1 = inf``, where the goal
    cannot be reached). ``meta[v] = (start, length)`` of node ``v``'s staircase in ``pool``; the goal's
    staircase is the front of the solutions (``h(goal) = 0``, so ``f = g`` there).

    The bucket queue pops in non-decreasing ``f1`` (LIFO within one value), not full lexicographic
    order. Every truncated check stays sound (an earlier label at a node, or an earlier solution, has
    ``g1``/cost no larger), but a solution can now be dominated by a later one with the *same* ``c1``;
    those are marked dead in ``alive`` when the later one arrives. (With the lexicographic heap that
    never happens, and the same code runs.) With ``max_solutions`` alive, the search stops once ``f1``
    passes the last solution's ``c1``.

    Returns ``DONE``, ``GROW`` (see the module docstring) or ``OVERFLOW`` (the pool would exceed
    ``max_entries``). Counters and stats stay in ``state``.
    """
    used, nexp, nsol, nalive, npush, ndrop, maxopen, stop_after = _load_counters(state)
    qs = (state[S_Q0], state[S_Q1], state[S_Q2], state[S_Q3], state[S_Q4])
    status = np.int64(DONE)
    while _queue_open(c1, qs) > 0:
        qs, entry, v, f1, g1, gx, gy, par, pnode = _queue_front(c1, h1, qa, qb, qs, node_h, swap, enode)
        if stop_after >= 0 and f1 > stop_after:
            break
        # Room for the worst case of this expansion: its label, a solution, its children, a regrown staircase.
        need_pool = used + _stair_regrow_size(meta[v, 1], gx)
        if need_pool > max_entries:
            status = np.int64(OVERFLOW)
            break
        need_queue = _queue_fill(c1, qs) + indptr[v + 1] - indptr[v]
        if _out_of_room(nexp, enode.shape[0], nsol, sol_labels.shape[0], need_queue, qa.shape[0], need_pool,
                        pool.shape[0]):
            _ask_for_room(state, need_pool, need_queue)
            status = np.int64(GROW)
            break
        qs, hole = _queue_remove(c1, qa, qb, qs, entry)
        while hole >= 0:
            hole = _queue_settle(c1, qa, qs, hole)
        fx = gx + node_h[v, 0]
        fy = gy + node_h[v, 1]
        # Lazy checks at extraction: the solutions (goal's staircase, with f), then node v (with g).
        if _stair_covers(pool, meta, goal, fx, fy) or _stair_covers(pool, meta, v, gx, gy):
            ndrop += 1
            continue
        enode[nexp] = v
        epar[nexp] = par
        label = nexp
        nexp += 1
        used = _stair_insert(pool, meta, used, v, gx, gy)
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
                if _stops_at_once(c1):
                    break
                stop_after = _stop_value(c1, f1)
            continue  # going on from the goal would only make paths that revisit it
        for a in range(indptr[v], indptr[v + 1]):
            w = arcs[a, 0]
            if w == pnode or not _reaches_goal(h1, w):
                continue
            ngx = gx + arcs[a, 1]
            ngy = gy + arcs[a, 2]
            nfx = ngx + node_h[w, 0]
            nfy = ngy + node_h[w, 1]
            # Cheap checks at generation (O(1) each): solutions with f, node w with g.
            if _stair_covers(pool, meta, goal, nfx, nfy) or _stair_covers(pool, meta, w, ngx, ngy):
                continue
            ng1 = g1 + c1[a]
            qs = _queue_push(c1, qa, qb, qs, swap, w, label, v, ng1, ngx, ngy, nfx, nfy, ng1 + h1[w])
            npush += 1
        maxopen = max(maxopen, _queue_open(c1, qs))
    _save_counters(state, used, nexp, nsol, nalive, npush, ndrop, maxopen, stop_after)
    state[S_Q0], state[S_Q1], state[S_Q2], state[S_Q3], state[S_Q4] = qs
    return status


# ---------------------------------------------------------------------- the generic kernel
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


@njit(cache=True, nogil=True)
def _on_path(enode, epar, label, w):
    while label >= 0:
        if enode[label] == w:
            return True
        label = epar[label]
    return False


@njit(cache=True, nogil=True)
def search_generic(indptr, heads, costs, h, goal, max_solutions, all_paths, foff, flen, fcap, g, f, gnew, fnew,
                   fpool, enode, epar, sol_labels, sol_cost, sg, snd, spr, free, hq, state):
    """LTMOA* with linear-scan fronts for any ``k``; ``all_paths`` keeps labels with equal costs.

    Generated labels live in slots (``sg`` rows of g, node ``snd``, parent label ``spr``) recycled
    through the ``free`` stack; their f lives in ``hq``, a binary heap (:mod:`services.planner.search.heap`)
    of rows ``(f_1 .. f_k, slot)`` ordered lexicographically by f, as long as the slot arrays (its last row
    is the scratch row of a push: the room check's slack of one, the label being expanded, covers it).
    Default mode keeps truncated vectors (objectives 2..k) in the fronts and prunes on weak
    dominance; all-paths mode keeps full vectors, prunes on strict dominance only and rejects a node
    already on the label's path. The goal's front is the solutions' front. ``g``, ``f``, ``gnew``,
    ``fnew`` are scratch vectors of length k. Queue state: ``state[S_Q0:S_Q0 + 3]`` = (heap size, slots
    used, free slots). Returns ``DONE`` or ``GROW``.
    """
    k = costs.shape[1]
    cut = 0 if all_paths else 1
    fused, nexp, nsol, nalive, npush, ndrop, maxopen, stop = _load_counters(state)
    size, nslots, nfree = state[S_Q0], state[S_Q1], state[S_Q2]
    status = np.int64(DONE)
    while size > 0:
        slot = np.int64(hq[0, k])
        v = snd[slot]
        need_pool = fused + max(4, 2 * fcap[v])
        need_queue = nslots + indptr[v + 1] - indptr[v]
        if _out_of_room(nexp, enode.shape[0], nsol, sol_labels.shape[0], need_queue, sg.shape[0], need_pool,
                        fpool.shape[0]):
            _ask_for_room(state, need_pool, need_queue)
            status = np.int64(GROW)
            break
        for i in range(k):
            f[i] = hq[0, i]
            g[i] = sg[slot, i]
        size -= 1
        hole = 0 if size > 0 else -1  # the last entry sinks from the root
        while hole >= 0:
            hole = sink(hq, hole, size, k, 2, k + 1)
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
            nalive += 1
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
                sg[s, i] = gnew[i]
            snd[s] = w
            spr[s] = label
            npush += 1
            sc = hq.shape[0] - 1  # the scratch row
            for i in range(k):
                hq[sc, i] = fnew[i]
            hq[sc, k] = s
            j = size
            while j > 0:
                j = rise(hq, j, sc, k, 2, k + 1)
            place(hq, -1 - j if j < 0 else j, sc, k + 1)
            size += 1
        maxopen = max(maxopen, size)
    _save_counters(state, fused, nexp, nsol, nalive, npush, ndrop, maxopen, stop)
    state[S_Q0], state[S_Q1], state[S_Q2] = size, nslots, nfree
    return status
