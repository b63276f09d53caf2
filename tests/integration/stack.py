"""The integration tests' stack: :class:`mopp.testing.Stack` (shared with ``bench/``)."""

from mopp.testing import Stack, free_port

__all__ = ["Stack", "free_port"]
