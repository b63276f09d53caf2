"""MOPP's top layer: the ``mopp`` command line and the tools around the services.

Layers point down only: ``shared`` (bus contract and runtime) <- ``services.*`` (pure algorithms, then the thin
services) <- ``mopp`` (tools: the synthetic town, the demo, and the CLI that dispatches every command).
"""
