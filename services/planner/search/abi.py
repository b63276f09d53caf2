"""How Python and the planner kernels talk: status codes and the layout of the resumable ``state`` array.

Kept apart from :mod:`services.planner.search.kernels` (which imports numba) so that the Python side
can read them without loading numba, for instance when it runs the ahead-of-time build
(:mod:`services.planner.search.aot`).
"""

from __future__ import annotations

# Status codes of the resumable kernels: finished, a limit would be exceeded, arrays must grow first.
DONE, OVERFLOW, GROW = 0, 1, 2
# Layout of the int64 ``state`` array through which the kernels are resumed: counters, the sizes a GROW
# asks for, then five words that belong to the queue (see each kernel).
(S_USED, S_NEXP, S_NSOL, S_NALIVE, S_NPUSH, S_NDROP, S_MAXOPEN, S_STOP, S_NEED_POOL, S_NEED_QUEUE,
 S_Q0, S_Q1, S_Q2, S_Q3, S_Q4) = range(15)
STATE_SIZE = 15
