"""MOPP's middle layer: one package per service. A service imports ``shared`` and itself, never another
service (docs/architecture.md)."""

__all__ = ["detector", "planner", "replay", "slam"]
