"""The one heap of the numba kernels: a d-ary min-heap over the rows of a float64 matrix.

Entry ``i`` of a heap of ``size`` entries is row ``i`` of ``a`` (``0 <= i < size``), all ``ncol`` columns
of it; entries are ordered lexicographically on the first ``nkey`` columns, and the root (row 0) is the
least. The other columns ride along (a node, a parent, a packed pair: anything exact in a float64).
``arity`` is the number of children (entry ``i``'s are ``arity * i + 1 .. arity * i + arity``).

Why this shape: one entry is one contiguous row, so a comparison reads no second array, and a 4-ary heap
of 32-byte rows has its four children in two cache lines. Both sift directions use the hole technique
(entries move one way into a hole; the moving entry is written once, at the end).

Why single steps, and why generated code: the kernels inline these (``@overload(inline="always")``),
and numba reference-counts an array handed to an inlined helper wherever the helper's body keeps it
across a loop, which in a search loop costs atomic operations (a first version with loops over ``nkey``,
``arity`` and ``ncol`` made the staircase search 10-20 % slower). So each helper does one level, the loop
over the levels stays in the kernel, and where ``nkey``, ``arity`` and ``ncol`` are literal integers at
the call site (they are in every kernel but the generic one's ``k``) numba gets straight-line code
written out for those numbers (:func:`_source`); otherwise the plain functions below, with loops:

* push: write the new entry into the **scratch row** ``s`` (any row the heap does not use; the kernels
  use the matrix's last row, so a heap of ``size`` entries needs ``size + 2`` rows to push), then
  ``j = size; while j > 0: j = rise(...)`` with ``rise`` returning the next hole or ``-1 - j`` when the
  entry stops at ``j``; then ``place(a, j, s, ncol)``.
* pop: read row 0, ``size -= 1``, and while ``hole >= 0``: ``hole = sink(a, hole, size, ...)``, starting
  from ``hole = 0`` when ``size > 0``: the former last entry (row ``size``) sinks from the root.

numba's disk cache stamps ``kernels.py`` only, not what it inlines from here: after editing this file
alone, touch ``kernels.py`` (or delete its ``.nbi``/``.nbc`` files), or the JIT keeps running the old code.
The ahead-of-time build's stamp (:mod:`services.planner.search.aot`) includes this file.

A heapsort in plain Python (the functions as written; numba compiles its own versions) shows the calls:

>>> import numpy as np
>>> a = np.zeros((8, 2))  # 6 entries (key, payload), room for the scratch row
>>> size = 0
>>> for key, payload in [(3, 30), (1, 10), (2, 20), (1, 11), (0, 5), (2, 19)]:
...     s = a.shape[0] - 1
...     a[s] = key, payload
...     j = size
...     while j > 0:
...         j = rise(a, j, s, 1, 4, 2)
...     j = -1 - j if j < 0 else j
...     place(a, j, s, 2)
...     size += 1
>>> out = []
>>> while size > 0:
...     out.append(tuple(int(x) for x in a[0]))
...     size -= 1
...     hole = 0 if size > 0 else -1
...     while hole >= 0:
...         hole = sink(a, hole, size, 1, 4, 2)
>>> [key for key, _ in out]
[0, 1, 1, 2, 2, 3]
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from numba import types
from numba.extending import overload

__all__ = ["before", "place", "rise", "sink"]

# The plain functions are what numba compiles when the numbers are not literal (no type hints: numba
# requires an implementation's signature to equal the overload's).


def before(a, i, j, nkey):
    """Whether row ``i`` of ``a`` comes strictly before row ``j`` (lexicographic on ``nkey`` columns).

    Element reads only (no row views: a view is an array, and arrays are reference-counted).
    """
    for c in range(nkey):
        x = a[i, c]
        y = a[j, c]
        if x != y:
            return x < y
    return False


def place(a, j, s, ncol):
    """Copy row ``s`` into row ``j`` (the moving entry reaching its place)."""
    for c in range(ncol):
        a[j, c] = a[s, c]


def rise(a, j, s, nkey, arity, ncol):
    """One level of a push: the entry in row ``s`` stands at hole ``j > 0``.

    If it comes before its parent, the parent moves down into the hole and the parent's place is the
    next hole (returned); otherwise ``-1 - j``: the entry belongs at ``j``. Equal keys stay below (a new
    entry goes after the equal ones above it).
    """
    p = (j - 1) // arity
    if before(a, s, p, nkey):
        place(a, j, p, ncol)
        return p
    return -1 - j


def sink(a, hole, size, nkey, arity, ncol):
    """One level of a pop: the entry in row ``size`` (the former last) stands at ``hole``.

    The least child moves up into the hole if it comes before the entry, and its place is the next
    hole (returned); otherwise the entry is written into the hole and ``-1`` is returned. Among equal
    children the first wins.
    """
    c = arity * hole + 1
    if c < size:
        b = c
        for t in range(1, arity):
            e = c + t
            if e < size and before(a, e, b, nkey):
                b = e
        if before(a, b, size, nkey):
            place(a, hole, b, ncol)
            return b
    place(a, hole, size, ncol)
    return -1


# ---------------------------------------------------------------------- the numba versions
def _less(i: str, j: str, nkey: int, c: int = 0) -> str:
    """``before`` as one expression, for ``nkey`` known."""
    x, y = f"a[{i}, {c}]", f"a[{j}, {c}]"
    if c == nkey - 1:
        return f"{x} < {y}"
    return f"({x} < {y} or ({x} == {y} and {_less(i, j, nkey, c + 1)}))"


def _copy(j: str, s: str, ncol: int, indent: str) -> str:
    return "".join(f"{indent}a[{j}, {c}] = a[{s}, {c}]\n" for c in range(ncol))


@functools.cache
def _source(name: str, nkey: int, arity: int, ncol: int) -> Callable[..., object]:
    """``name`` written out without loops for these (literal) numbers: what numba compiles inline."""
    if name == "before":
        text = f"def before(a, i, j, nkey):\n    return {_less('i', 'j', nkey)}\n"
    elif name == "place":
        text = "def place(a, j, s, ncol):\n" + (_copy("j", "s", ncol, "    ") or "    pass\n")
    elif name == "rise":
        # j > 0: a shift when arity is a power of two (numba's // adds Python's floor-division fix-ups)
        parent = f"(j - 1) >> {arity.bit_length() - 1}" if arity & (arity - 1) == 0 else f"(j - 1) // {arity}"
        text = (f"def rise(a, j, s, nkey, arity, ncol):\n    p = {parent}\n"
                f"    if {_less('s', 'p', nkey)}:\n{_copy('j', 'p', ncol, '        ')}        return p\n"
                "    return -1 - j\n")
    else:
        children = "".join(f"        e = c + {t}\n        if e < size and {_less('e', 'b', nkey)}:\n            b = e\n"
                           for t in range(1, arity))
        text = (f"def sink(a, hole, size, nkey, arity, ncol):\n    c = {arity} * hole + 1\n    if c < size:\n"
                f"        b = c\n{children}        if {_less('b', 'size', nkey)}:\n"
                f"{_copy('hole', 'b', ncol, '            ')}            return b\n"
                f"{_copy('hole', 'size', ncol, '    ')}    return -1\n")
    scope: dict[str, object] = {}
    exec(compile(text, f"<heap.{name} nkey={nkey} arity={arity} ncol={ncol}>", "exec"), scope)  # noqa: S102
    return scope[name]


def _literal(*values: object) -> bool:
    return all(isinstance(v, types.IntegerLiteral) for v in values)


def _value(v: object) -> int:
    return int(v.literal_value)


@overload(before, prefer_literal=True, inline="always")
def _ol_before(a, i, j, nkey):
    return _source("before", _value(nkey), 0, 0) if _literal(nkey) else before


@overload(place, prefer_literal=True, inline="always")
def _ol_place(a, j, s, ncol):
    return _source("place", 0, 0, _value(ncol)) if _literal(ncol) else place


@overload(rise, prefer_literal=True, inline="always")
def _ol_rise(a, j, s, nkey, arity, ncol):
    if _literal(nkey, arity, ncol):
        return _source("rise", _value(nkey), _value(arity), _value(ncol))
    return rise


@overload(sink, prefer_literal=True, inline="always")
def _ol_sink(a, hole, size, nkey, arity, ncol):
    if _literal(nkey, arity, ncol):
        return _source("sink", _value(nkey), _value(arity), _value(ncol))
    return sink
