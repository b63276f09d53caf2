"""MOPP's top layer: the ``mopp`` command line and the tools around the services.

Layers point down only: ``shared`` (bus contract and runtime) <- ``services.*`` (pure algorithms, then the thin
services) <- ``mopp`` (tools: the synthetic town, the demo, and the CLI that dispatches every command).
"""

from shared.lazy_exports import lazy_exports

_EXPORTS = {
    "main": "mopp.cli",
    "Stack": "mopp.testing",
    "Supervisor": "mopp.supervisor",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
