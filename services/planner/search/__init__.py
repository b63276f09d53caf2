"""The exact multi-objective (Pareto) path search: plain data in, the complete Pareto set out.

The front door: build a :class:`CostGraph` (``from_edges``, ``from_arrays`` or
:func:`read_edge_file`), call :func:`pareto_paths`, read the :class:`ParetoResult`. Which compiled
kernels run is the ``kernels=`` argument (:mod:`services.planner.search.kernelset`). The method and its
measurements: ``docs/planner-search.md``. Front-door names are imported on first use.

>>> from services.planner.search import CostGraph, pareto_paths
>>> graph = CostGraph.from_edges([(1, 2, (1, 5)), (2, 3, (1, 5)), (1, 3, (4, 0))], 2)
>>> pareto_paths(graph, 1, 3).costs()
[(2.0, 10.0), (4.0, 0.0)]
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "CostGraph": "services.planner.search.costgraph",
    "EdgeFile": "services.planner.search.costgraph",
    "EdgeFileError": "services.planner.search.costgraph",
    "read_edge_file": "services.planner.search.costgraph",
    "BACKENDS": "services.planner.search.pareto",
    "pareto_paths": "services.planner.search.pareto",
    "UNREACHABLE": "services.planner.search.result",
    "ParetoPath": "services.planner.search.result",
    "ParetoResult": "services.planner.search.result",
    "UnknownNodeError": "services.planner.search.result",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
