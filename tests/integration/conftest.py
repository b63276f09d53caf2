"""Fixtures of the interface tests (web, Foxglove, ROS 2): a router + planner holding a small map."""

from __future__ import annotations

import pytest

from mopp.testing import Stack
from tests.conftest import free_port
from tests.integration.mapfeed import publish_map


@pytest.fixture(scope="module")
def map_stack(tmp_path_factory):
    """A real router and planner on a free port, fed the short-route test map; yields the Stack."""
    stack = Stack(["router", "planner"], f"tcp/127.0.0.1:{free_port()}", tmp_path_factory.mktemp("logs"))
    stack.start()
    try:
        stack.events = stack.call(publish_map)
        yield stack
    finally:
        stack.stop()
