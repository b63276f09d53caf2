"""One instance of each stateful service per bus, also when started by hand (not only by ``mopp up``).

Real router and planner processes. A second planner started by hand on the same bus refuses in one line
with exit code 2 while the first answers; a planner started the moment the first was killed with -9 (its
liveliness token may still linger) is not fooled and comes up.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from shared import keys

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def start_planner(endpoint: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.planner", "--connect", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def planner_pid(stack) -> int | None:
    replies = [r for r in stack.get(keys.stats("planner"), timeout=2.0) if r.ok]
    return replies[0].json()["pid"] if replies else None


def test_a_hand_started_second_planner_refuses_and_a_replacement_after_kill_9_starts(make_stack, endpoint):
    stack = make_stack(["router", "planner"])
    first = stack.child("planner").process
    assert planner_pid(stack) == first.pid

    second = start_planner(endpoint)
    _, err = second.communicate(timeout=60)
    assert second.returncode == 2, err
    said = [line for line in err.splitlines() if line.startswith("mopp planner:")]  # besides its log lines
    assert len(said) == 1 and "another planner is already running" in said[0] and str(first.pid) in said[0], err
    assert "Traceback" not in err
    assert planner_pid(stack) == first.pid  # the first one still answers, alone
    assert len([r for r in stack.get(keys.stats("planner"), timeout=2.0) if r.ok]) == 1

    os.kill(first.pid, signal.SIGKILL)
    first.wait(10)
    replacement = start_planner(endpoint)  # at once: the old token may not be gone yet
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and replacement.poll() is None and planner_pid(stack) != replacement.pid:
            time.sleep(0.3)
        assert replacement.poll() is None, replacement.communicate()[1]
        assert planner_pid(stack) == replacement.pid
    finally:
        replacement.send_signal(signal.SIGTERM)
        replacement.communicate(timeout=20)
