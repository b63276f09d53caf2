"""Fixtures of the interface tests (web, Foxglove, ROS 2): a router + planner holding a small map, and a short
synthetic sequence to replay into it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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


FRAMES = 40  # frames of the synthetic sequence of ``frames_root``


@pytest.fixture(scope="session")
def frames_root(tmp_path_factory) -> Path:
    """A 40-frame synthetic KITTI-layout sequence (short route) for ``mopp replay --kitti``; made once per run
    (the Foxglove and the ROS 2 recordings replay the same frames)."""
    root = tmp_path_factory.mktemp("synth")
    done = subprocess.run([sys.executable, "-m", "mopp.cli", "synth", "--out", str(root), "--route", "short",
                           "--frames", str(FRAMES), "--quiet", "--workers", "1"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return root
