"""The numpy-free path of ``mopp pareto``: a plain edge file read in pure Python, searched by a C kernel.

Why: a one-shot ``mopp pareto`` on a benchmark instance searches for 10-40 ms, but importing numpy alone costs
a fresh process 0.1-0.15 s of CPU, which put the command above the C++ LTMOA* binary's whole-process time
(bench/results/pareto-vs-ltmoa-2026-12-22.md). This path imports neither numpy nor numba: the file is read
with ``str.split`` and ``float``, and the search is :file:`native_kernel.c` (LTMOA*, the same search as the
plain-Python reference, :func:`~services.planner.search.reference.search_python`), loaded with ctypes.

The kernel is compiled once, at first use, with the system C compiler (``$CC``, else ``cc``) into
``<cache>/planner-native/<stamp>/`` (the stamp hashes the C source, the compiler and the CPU, like the
ahead-of-time numba build in aot.py); a failed build leaves ``failed`` there and is not retried (delete the
folder to retry). Whenever this path cannot answer exactly as the other kernels would (no compiler, a file
that is not plain ``u,v,c1..ck`` rows, costs whose sums could overflow, ``--all-paths``), :func:`search_file`
returns None and the caller takes the numpy path, which also words every error.

>>> import tempfile
>>> with tempfile.TemporaryDirectory() as folder:
...     path = Path(folder) / "edges.csv"
...     _ = path.write_text("1,2,1,5\\n2,3,1,5\\n1,3,4,0\\n")
...     result = search_file(path, 1, 3)
>>> result is None or [(p.nodes, p.cost) for p in result.paths] == [([1, 2, 3], (2.0, 10.0)), ([1, 3], (4.0, 0.0))]
True
"""

from __future__ import annotations

import ctypes
import math
import os
import stat
import sys
import time
import zlib
from array import array
from collections.abc import Sequence
from operator import itemgetter
from pathlib import Path

from services.planner.search.result import UNREACHABLE, ParetoPath, ParetoResult, UnknownNodeError

__all__ = ["BACKEND", "PlainEdges", "choose_columns", "kernel", "read_plain", "search_file", "search_plain"]

BACKEND = "native"
SOURCE = Path(__file__).resolve().parent / "native_kernel.c"
LIBRARY, FAILED = "mosp_native.so", "failed"
MAX_FILE_BYTES = 1 << 30  # shared/edgefile.py's limits: a larger file goes the careful way (and is refused)
MAX_LINE_BYTES = 64 * 1024
MAX_DECLARED_NODES = 100_000_000
SAFE_SUM = 1e300  # column sums beyond this go the numpy way, which refuses those that overflow (in words)
_PLAIN = b"0123456789.,eE+-\n"
_INT32_MAX = 2**31 - 1


class PlainEdges:
    """A plain edge file as flat arrays: dense endpoints, the costs column by column, the dense order's ids.

    ``node_ids[d]`` is the id of dense node ``d`` (CostGraph's order: the nodes ``1..n`` a benchmark header
    declares, else the endpoints in first-seen order); ``index`` maps ids back, None when it is ``id - 1``.
    """

    __slots__ = ("node_ids", "index", "us", "vs", "columns", "names")

    def __init__(self, node_ids: Sequence[int], index: dict[int, int] | None, us: array, vs: array,
                 columns: list[array], names: Sequence[str] | None = None) -> None:
        self.node_ids, self.index, self.us, self.vs = node_ids, index, us, vs
        self.columns = columns  # one float64 array per objective
        self.names = tuple(names) if names is not None else tuple(f"c{i + 1}" for i in range(len(columns)))

    @property
    def rows(self) -> int:
        return len(self.us)

    @property
    def k(self) -> int:
        return len(self.columns)

    def dense(self, node: int) -> int | None:
        """The dense index of node id ``node``, or None when it is not a node."""
        if self.index is not None:
            return self.index.get(node)
        return node - 1 if isinstance(node, int) and 1 <= node <= len(self.node_ids) else None

    def describe(self, directed: bool) -> str:
        """What ``repr(CostGraph)`` says of the same graph (the table's last line)."""
        kind = "directed" if directed else "undirected"
        return f"CostGraph({kind}, nodes={len(self.node_ids)}, edges={self.rows}, objectives={self.k})"


def read_plain(path: str | Path) -> PlainEdges | None:
    """The rows of a plain edge file, the same as shared/edgefile.py's readers give: an optional ``# n= m= k=``
    first line, an optional header row (``[kind,]a,b,name...``: ``mopp slam-offline``'s files), then
    ``[kind,]u,v,c1..ck`` rows whose ids and costs are plain digits; None for anything else (comments or blank
    lines further down, spaces, a malformed or negative number, a header that disagrees): the careful reader
    then reads it, or words what is wrong."""
    try:
        info = os.stat(path)
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_FILE_BYTES:  # /dev/zero: the careful reader
            return None
        with open(path, "rb") as handle:
            data = handle.read(MAX_FILE_BYTES + 1)
    except OSError:
        return None
    declared: tuple[int, int, int] | None = None
    if data.startswith(b"#"):
        first, _, data = data.partition(b"\n")
        declared = _benchmark_header(first.decode("ascii", errors="replace").strip())
        if declared is None:
            return None
    names: tuple[str, ...] | None = None
    first, _, rest = data.partition(b"\n")
    if first.translate(None, _PLAIN):  # a header row (``kind,a,b,distance``, as mopp slam-offline writes)?
        columns_of = _header_row(first)
        if columns_of is None:
            return None
        has_kind, names = columns_of
        data = _without_kind(rest) if has_kind else rest
        if data is None:
            return None
    data = data.rstrip(b"\n")
    if not data or data.translate(None, _PLAIN):  # a byte that is not a digit, sign, point, e, comma, newline
        return None
    body = data.decode("ascii")
    lines = body.split("\n")
    width = lines[0].count(",") + 1
    k = width - 2
    if k < 1 or max(map(len, lines)) >= MAX_LINE_BYTES or any(line.count(",") != width - 1 for line in lines):
        return None
    if names is not None and len(names) != k:
        return None
    fields = body.replace("\n", ",").split(",")
    rows = len(lines)
    us_text, vs_text = fields[0::width], fields[1::width]
    ids_text = "".join(us_text) + "".join(vs_text)
    if any(c in ids_text for c in "+.eE"):  # ids are digits and signs only (int() would take "+3")
        return None
    try:
        us_ids, vs_ids = list(map(int, us_text)), list(map(int, vs_text))
        columns = [array("d", map(float, fields[2 + c::width])) for c in range(k)]
    except ValueError:
        return None
    if any(min(column) < 0.0 or max(column) == math.inf for column in columns):  # no NaN: no letters but e/E
        return None
    low, high = min(min(us_ids), min(vs_ids)), max(max(us_ids), max(vs_ids))
    if not (low >= -(2**63) and high < 2**63):
        return None
    if declared is not None:
        n, m, hk = declared
        if hk != k or m != rows or low < 1 or high > n or n > MAX_DECLARED_NODES or n > _INT32_MAX:
            return None
        # nodes 1..n come first in CostGraph's dense order, and every endpoint is one of them: dense = id - 1
        return PlainEdges(range(1, n + 1), None, array("i", [u - 1 for u in us_ids]),
                          array("i", [v - 1 for v in vs_ids]), columns, names)
    index: dict[int, int] = {}
    for u, v in zip(us_ids, vs_ids, strict=True):  # CostGraph's dense order: endpoints in first-seen order
        index.setdefault(u, len(index))
        index.setdefault(v, len(index))
    if len(index) > _INT32_MAX or rows > _INT32_MAX:
        return None
    return PlainEdges(list(index), index, array("i", [index[u] for u in us_ids]),
                      array("i", [index[v] for v in vs_ids]), columns, names)


def _header_row(line: bytes) -> tuple[bool, tuple[str, ...]] | None:
    """``(has kind column, cost names)`` of a header row as shared/edgefile.py's ``header_columns`` reads it
    (neither of the first two fields an integer; ``kind`` first declares the kind column; an empty name is
    ``c<i>``), or None when it is not one (or is not UTF-8)."""
    try:
        fields = [field.strip() for field in line.decode("utf-8").strip().split(",")]
    except UnicodeDecodeError:
        return None
    if len(fields) < 2 or any(_is_int_text(field) for field in fields[:2]):
        return None
    has_kind = fields[0].lower() == "kind"
    names = tuple(name or f"c{i + 1}" for i, name in enumerate(fields[3 if has_kind else 2:]))
    return (has_kind, names) if names else None


def _is_int_text(text: str) -> bool:
    digits = text[1:] if text.startswith("-") else text
    return digits.isascii() and digits.isdigit()


def _without_kind(data: bytes) -> bytes | None:
    """The rows with their leading kind field cut off (the planner ignores it); None when a row has none."""
    rows = data.rstrip(b"\n").split(b"\n")
    cut = [row.partition(b",")[2] for row in rows]
    if not all(cut):
        return None
    return b"\n".join(cut)


def _benchmark_header(line: str) -> tuple[int, int, int] | None:
    """``# n=<n> m=<m> k=<k>`` (shared/edgefile.py's ``_BENCHMARK_HEADER``) as numbers, else None."""
    parts = line[1:].split()
    if len(parts) != 3 or [p[:2] for p in parts] != ["n=", "m=", "k="]:
        return None
    values = [p[2:] for p in parts]
    if not all(v.isascii() and v.isdigit() for v in values):
        return None
    n, m, k = map(int, values)
    return n, m, k


def search_file(path: str | Path, start: int, goal: int, *, directed: bool = False,
                objectives: Sequence[int] | None = None, max_paths: int | None = None) -> ParetoResult | None:
    """:func:`~services.planner.search.pareto.pareto_paths` of a plain edge file, without numpy; None when this
    path cannot answer (see the module docstring). ``objectives``: 0-based columns, in order.

    Raises:
        UnknownNodeError: ``start`` or ``goal`` is not a node of the file (the same words as pareto_paths).
    """
    t0 = time.perf_counter()
    lib = kernel()
    if lib is None:
        return None
    edges = read_plain(path)
    if edges is None:
        return None
    if objectives is not None:
        edges = choose_columns(edges, objectives)
    return search_plain(lib, edges, start, goal, directed=directed, max_paths=max_paths, t0=t0)


def choose_columns(edges: PlainEdges, chosen: Sequence[int]) -> PlainEdges:
    """The same rows with the costs of 0-based columns ``chosen``, in that order."""
    return PlainEdges(edges.node_ids, edges.index, edges.us, edges.vs, [edges.columns[c] for c in chosen],
                      [edges.names[c] for c in chosen])


def search_plain(lib: ctypes.CDLL, edges: PlainEdges, start: int, goal: int, *, directed: bool = False,
                 max_paths: int | None = None, t0: float | None = None) -> ParetoResult | None:
    """The search on rows already read; None when the sums could overflow (the numpy path refuses those in
    words) or the kernel ran out of memory."""
    t0 = time.perf_counter() if t0 is None else t0
    s, t = _dense(edges, start, "start"), _dense(edges, goal, "goal")
    k = edges.k
    if s == t:
        return ParetoResult([ParetoPath([int(start)], tuple(0.0 for _ in range(k)))], True, None, 0,
                            time.perf_counter() - t0, 0.0, "trivial")
    if any(not sum(column) <= SAFE_SUM for column in edges.columns):  # CostGraph refuses sums that overflow
        return None
    limit = -1 if max_paths is None else max_paths + 1
    handle = ctypes.c_void_p()
    costs = array("d")
    for column in edges.columns:
        costs.extend(column)
    status = lib.mosp_search(len(edges.node_ids), edges.rows, k, _pointer(edges.us), _pointer(edges.vs),
                             _pointer(costs),
                             int(directed), s, t, limit, ctypes.byref(handle))
    if status != 0:
        return None
    try:
        sizes = (ctypes.c_int64 * 3)()
        lib.mosp_sizes(handle, sizes)
        count, total, expanded = sizes
        out_costs, offsets, nodes = array("d", bytes(8 * count * k)), array("q", bytes(8 * (count + 1))), \
            array("i", bytes(4 * total))
        lib.mosp_copy(handle, _pointer(out_costs), _pointer(offsets), _pointer(nodes))
    finally:
        lib.mosp_free(handle)
    ids = edges.node_ids
    found = [(tuple(out_costs[i * k:(i + 1) * k]), [ids[v] for v in nodes[offsets[i]:offsets[i + 1]]])
             for i in range(count)]
    ordered = sorted(found, key=itemgetter(0))  # found in lexicographic order, or nearly so (Timsort: O(n))
    complete, reason = True, None
    if not ordered:
        reason = UNREACHABLE
    if max_paths is not None and len(ordered) > max_paths:
        ordered, complete = ordered[:max_paths], False
        reason = f"truncated to max_paths={max_paths}; more efficient paths exist"
    paths = [ParetoPath(nodes_, cost) for cost, nodes_ in ordered]
    return ParetoResult(paths, complete, reason, int(expanded), time.perf_counter() - t0, 0.0, BACKEND)


def _dense(edges: PlainEdges, node: int, role: str) -> int:
    at = edges.dense(node)
    if at is None:
        raise UnknownNodeError(f"{role} node {node!r} is not in the graph ({len(edges.node_ids)} nodes)")
    return at


def _pointer(buffer: array) -> int:
    return buffer.buffer_info()[0]


# ---------------------------------------------------------------------- the kernel: built once, then loaded
_loaded: list[ctypes.CDLL | None] = []


def kernel() -> ctypes.CDLL | None:
    """The compiled kernel, built into the cache first if it is not there; None when it cannot be built
    (``MOPP_NATIVE=0`` turns this path off)."""
    if _loaded:
        return _loaded[0]
    lib = None
    if os.environ.get("MOPP_NATIVE", "1") != "0":
        folder = build_folder()
        library = folder / LIBRARY
        try:
            if not library.exists() and not (folder / FAILED).exists():
                _build(folder)
        except OSError as exc:  # an unwritable cache: the numpy kernels answer instead
            print(f"planner kernels: cannot build the native kernel in {folder} ({exc.strerror or exc}); "
                  "using the numpy kernels", file=sys.stderr)
        if library.exists():
            lib = _load(library)
    _loaded.append(lib)
    return lib


def cache_root() -> Path:
    """Where the builds live (the numba build's cache, aot.py: ``$MOPP_CACHE_DIR`` or ``~/.cache/mopp``)."""
    base = os.environ.get("MOPP_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mopp"
    return Path(base) / "planner-native"


def compiler() -> str:
    return os.environ.get("CC") or "cc"


def build_folder() -> Path:
    """The build for this source, compiler and CPU."""
    material = SOURCE.read_bytes() + f"|{compiler()}|{sys.platform}|{_cpu()}".encode()
    return cache_root() / f"{zlib.crc32(material):08x}{zlib.adler32(material):08x}"


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as info:
            head = info.read(8192)
    except OSError:
        import platform

        return f"{platform.machine()}|{platform.processor()}"
    return "|".join(line for line in head.splitlines() if line.startswith(("model name", "flags", "cpu family")))


def _build(folder: Path) -> None:
    """Compile the kernel into ``folder`` (written under a temporary name, then renamed: a reader never sees
    half a library); a failure leaves ``failed`` with the compiler's words."""
    folder.mkdir(parents=True, exist_ok=True)
    partial = folder / f"{LIBRARY}.{os.getpid()}.tmp"
    import subprocess  # only to build: not on every run

    command = [compiler(), "-O2", "-march=native", "-fno-fast-math", "-ffp-contract=off", "-shared", "-fPIC",
               "-o", str(partial), str(SOURCE), "-lm"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    except (OSError, subprocess.SubprocessError) as exc:  # no compiler
        (folder / FAILED).write_text(f"{' '.join(command)}: {exc}\n")
        print(f"planner kernels: no C compiler for the native kernel ({compiler()}; {folder / FAILED}); using the "
              "numpy kernels", file=sys.stderr)
        return
    if done.returncode != 0 or not partial.exists():
        (folder / FAILED).write_text(f"{' '.join(command)}: exit {done.returncode}\n{done.stderr[-4000:]}")
        partial.unlink(missing_ok=True)
        print(f"planner kernels: the native kernel did not build ({folder / FAILED}; not retried); using the "
              "numpy kernels", file=sys.stderr)
        return
    os.replace(partial, folder / LIBRARY)


def _load(library: Path) -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL(str(library))
    except OSError:
        return None
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.mosp_search.argtypes = [ctypes.c_int, i64, ctypes.c_int, p, p, p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                i64, ctypes.POINTER(ctypes.c_void_p)]
    lib.mosp_search.restype = ctypes.c_int
    lib.mosp_sizes.argtypes = [p, ctypes.POINTER(i64)]
    lib.mosp_sizes.restype = None
    lib.mosp_copy.argtypes = [p, p, p, p]
    lib.mosp_copy.restype = None
    lib.mosp_free.argtypes = [p]
    lib.mosp_free.restype = None
    return lib
