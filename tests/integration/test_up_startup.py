"""``mopp up`` when its router cannot start or its endpoint is taken: a clear line and a quick exit.

Real ``mopp up`` processes, a real router, real listening sockets holding the ports.
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from mopp.supervisor import StartupError, Supervisor
from mopp.testing import slowness

pytestmark = pytest.mark.integration


def mopp_up(endpoint: str, services: str, *, timeout_s: float = 40.0) -> tuple[subprocess.CompletedProcess, float]:
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "mopp.cli", "up", "--listen", endpoint, "--services", services,
                             "--timeout", "10"], capture_output=True, text=True, timeout=timeout_s)
    return result, time.monotonic() - started


@pytest.fixture
def held_port():
    """A port held by a plain listening socket (not Zenoh)."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


def wait_for_line_on(stream, text: str, process: subprocess.Popen, max_lines: int = 50) -> None:
    """Read ``stream`` until a line containing ``text``; on failure kill ``process`` and show what it said."""
    seen = []
    for _ in range(max_lines):
        line = stream.readline()
        seen.append(line)
        if not line or text in line:
            break
    if text not in seen[-1]:
        process.kill()
        raise AssertionError(f"never printed {text!r}:\n{''.join(seen)}")


def error_lines(result: subprocess.CompletedProcess) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("mopp up:")]


def test_up_refuses_a_port_held_by_another_program_within_its_timeout(held_port):
    endpoint = f"tcp/127.0.0.1:{held_port}"
    result, elapsed = mopp_up(endpoint, "router,planner")
    assert result.returncode == 2
    [line] = error_lines(result)
    assert endpoint in line and "already in use" in line
    assert elapsed < 10
    assert "Traceback" not in result.stderr


def test_up_refuses_a_host_that_does_not_resolve():
    result, elapsed = mopp_up("tcp/no-such-host.invalid:7447", "router,planner")
    assert result.returncode == 2
    [line] = error_lines(result)
    assert "no-such-host.invalid" in line and "does not resolve" in line
    assert elapsed < 10


def test_a_second_up_on_a_taken_endpoint_refuses_and_the_first_stack_keeps_serving(make_stack, endpoint):
    stack = make_stack(["router", "planner"])
    again, _ = mopp_up(endpoint, "router,planner")
    assert again.returncode == 2 and "already in use" in error_lines(again)[0]
    joining, _ = mopp_up(endpoint, "planner")
    assert joining.returncode == 2
    assert "planner already alive on the bus" in error_lines(joining)[0]
    assert stack.child("planner").running()
    [reply] = stack.get("mopp/stats/*")
    assert reply.key == "mopp/stats/planner"


def test_ctrl_c_stops_up_while_its_services_are_still_starting(endpoint):
    up = subprocess.Popen([sys.executable, "-m", "mopp.cli", "up", "--listen", endpoint, "--services",
                           "router,planner", "--timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True)
    # An event, not a sleep: once the supervisor logged that it started the planner, the signal lands while it
    # waits for the services (the planner takes seconds to load); a fixed sleep landed anywhere under load.
    wait_for_line_on(up.stderr, "started service=planner", up)
    started = time.monotonic()
    up.send_signal(signal.SIGINT)
    try:
        _, err = up.communicate(timeout=15)
    finally:
        up.kill()
    assert up.returncode == 130, err
    assert time.monotonic() - started < 12 * slowness()  # stopping what started takes longer on a loaded machine
    assert "interrupted while starting" in err


def test_supervisor_stops_waiting_when_the_router_dies_before_it_is_up(held_port, tmp_path):
    endpoint = f"tcp/127.0.0.1:{held_port}"
    supervisor = Supervisor.for_services(["router", "planner"], endpoint, logging.getLogger("test"),
                                         env=dict(os.environ), log_dir=str(tmp_path))
    supervisor.start_all()
    started = time.monotonic()
    try:
        with pytest.raises(StartupError, match=r"the router exited with code 2 before it was up on tcp/127"):
            asyncio.run(supervisor.wait_alive(30))
    finally:
        supervisor.stop_all()
    assert time.monotonic() - started < 15
    assert "Address already in use" in (tmp_path / "router.log").read_text()
