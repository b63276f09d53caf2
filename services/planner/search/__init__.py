"""The exact multi-objective (Pareto) path search: plain data in, the complete Pareto set out.

The front door: build a :class:`CostGraph` (``from_edges``, ``from_arrays`` or
:func:`read_edge_file`), call :func:`pareto_paths`, read the :class:`ParetoResult`. Which compiled
kernels run is the ``kernels=`` argument (:mod:`services.planner.search.kernelset`). The method and its
measurements: ``docs/planner-search.md``.

>>> from services.planner.search import CostGraph, pareto_paths
>>> graph = CostGraph.from_edges([(1, 2, (1, 5)), (2, 3, (1, 5)), (1, 3, (4, 0))], 2)
>>> pareto_paths(graph, 1, 3).costs()
[(2.0, 10.0), (4.0, 0.0)]
"""

from services.planner.search.costgraph import CostGraph, EdgeFile, EdgeFileError, read_edge_file
from services.planner.search.pareto import BACKENDS, pareto_paths
from services.planner.search.result import UNREACHABLE, ParetoPath, ParetoResult, UnknownNodeError

__all__ = [
    "BACKENDS",
    "UNREACHABLE",
    "CostGraph",
    "EdgeFile",
    "EdgeFileError",
    "ParetoPath",
    "ParetoResult",
    "UnknownNodeError",
    "pareto_paths",
    "read_edge_file",
]
