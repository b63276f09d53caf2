"""Two hosts (Linux network namespaces), a router on each, meshed: what crosses, and planner replicas.

Real parts: a ``mopp router`` per host (``--connect`` the other, ``--mesh-interface eth0``), real planners
in vehicle namespaces, and on each host a feed (mopp/mesh_probe.py) publishing its vehicle's keyframes and
counts, the very messages SLAM and the detector send, with real-size camera frames beside them. Each
vehicle's planner runs on the *other* host, so its map reaches it only over the mesh. Skipped, with the
reason, where network namespaces are not allowed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mopp.mesh import Mesh, why_no_netns

pytestmark = pytest.mark.integration

CAR1, CAR2, FLEET = "mopp/car1", "mopp/car2", "mopp/fleet"
FROZEN_S = 2.0  # a replica hangs this long before it is killed, twice the asker's query timeout
FRAMES = 20  # camera frames each feed publishes at 10 Hz: ~19 MB that must stay on their host


def probe(mesh: Mesh, host: int, *args: str) -> subprocess.Popen:
    """A mopp/mesh_probe.py program on ``host``, its JSON lines on a pipe."""
    return mesh.popen(host, [sys.executable, "-m", "mopp.mesh_probe", *args], env=mesh.env, stdout=subprocess.PIPE,
                      text=True)


def lines(process: subprocess.Popen, timeout: float = 30.0) -> list[dict]:
    out, _ = process.communicate(timeout=timeout)
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def wait_ready(log: Path, timeout: float = 40.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and " ready" in log.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise AssertionError(f"{log.name} not ready after {timeout} s:\n{log.read_text(errors='replace')[-3000:]}")


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    if reason := why_no_netns():
        pytest.skip(f"no network namespaces here: {reason}")
    logs = tmp_path_factory.mktemp("mesh")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(Path.cwd()), os.environ.get("PYTHONPATH")])))
    with Mesh(2) as mesh:
        mesh.env, mesh.logs = env, logs

        def start(host: int, name: str, argv: list[str]) -> subprocess.Popen:
            return mesh.popen_logged(host, argv, logs / f"{name}.log", env)

        def planner(host: int, namespace: str, name: str, *extra: str) -> subprocess.Popen:
            process = start(host, name, [sys.executable, "-m", "services.planner", "--connect",
                                         mesh.hosts[host].local_endpoint, "--namespace", namespace, *extra])
            return process

        mesh.start, mesh.planner = start, planner
        for host in mesh.hosts:
            start(host.index, f"router{host.index}", mesh.router_argv(host, sys.executable, [CAR1, CAR2]))
        # each vehicle's planner on the other host: its map reaches it over the mesh only (started at once:
        # a service waits for its router)
        mesh.planners = {CAR2: planner(0, CAR2, "planner-car2"), CAR1: planner(1, CAR1, "planner-car1")}
        for host in mesh.hosts:
            wait_ready(logs / f"router{host.index}.log")
        wait_ready(logs / "planner-car2.log")
        wait_ready(logs / "planner-car1.log")
        yield mesh


def test_keyframes_cross_the_mesh_and_camera_frames_do_not(mesh):
    far = probe(mesh, 1, "watch", f"{CAR1}/**", "20", "--idle", "1.5")
    near = probe(mesh, 0, "watch", f"{CAR1}/**", "20", "--idle", "1.5")
    for watcher in (far, near):
        assert "watching" in watcher.stdout.readline()
    time.sleep(0.5)  # their subscriptions reach both routers
    _, tx0 = mesh.link_bytes(0)
    mesh.feeds = [probe(mesh, host, "feed", car, "--frames", str(FRAMES)) for host, car in ((0, CAR1), (1, CAR2))]
    seen_far, seen_near = lines(far)[-1]["seen"], lines(near)[-1]["seen"]
    _, tx1 = mesh.link_bytes(0)
    # the frames are there, on their own host (a frame may be dropped under load: they are sent drop-when-congested)
    assert seen_near.get("camera", 0) >= FRAMES // 2, seen_near
    assert "camera" not in seen_far, seen_far  # ... and never reached the other one
    assert seen_far.get("slam") == 12 and seen_far.get("detector") == 11, seen_far  # the map did
    frame_bytes = 2 * 376 * 1241
    assert tx1 - tx0 < FRAMES * frame_bytes / 20, (tx1 - tx0)  # not even a tenth of one frame a frame went out

    # each vehicle's map, planned on by the planner on the other host, asked from either host
    asks = {(host, namespace): probe(mesh, host, "ask", namespace, "1") for host, namespace in ((0, CAR1), (1, CAR2))}
    for where, ask in asks.items():
        answers = lines(ask)
        assert answers[-1] == {"asked": 1, "answered": 1}, (where, answers)
        assert answers[0]["paths"] >= 1, answers


def test_a_planner_replica_killed_with_9_loses_no_query_and_a_restarted_one_catches_up(mesh):
    if not getattr(mesh, "feeds", None):
        pytest.skip("needs the map fed by the test before")
    # two replicas of car1's planner: host 1's, and one on host 0 beside the asker (the one that answers first)
    local = mesh.planner(0, CAR1, "replica-car1", "--replica")
    wait_ready(mesh.logs / "replica-car1.log")
    asker = probe(mesh, 0, "ask", CAR1, "30", "--interval", "0.05", "--timeout", "1")
    assert '"ok": true' in asker.stdout.readline()  # it is asking
    # Frozen first, so that it surely dies holding a query (a plan here takes a millisecond), and longer than
    # a query may wait (1 s): a client that waits for the replica its query went to loses that query. Then
    # killed (the planner itself: `ip netns exec` execs its command).
    local.send_signal(signal.SIGSTOP)
    time.sleep(FROZEN_S)
    local.send_signal(signal.SIGKILL)
    answers = lines(asker, timeout=60)
    assert answers[-1] == {"asked": 30, "answered": 30}, [a for a in answers if not a.get("ok", True)]

    # it comes back (as `mopp up --replica` starts it beside the live twin on host 1), catches up from the feed's
    # snapshots, and answers alone once host 1's replica is killed
    mesh.start(0, "replica-car1-again", [sys.executable, "-m", "mopp.cli", "up", "--services", "planner",
                                         "--replica", "--no-restart", "--connect", mesh.hosts[0].local_endpoint,
                                         "--namespace", CAR1])
    wait_ready(mesh.logs / "replica-car1-again.log")
    asker = probe(mesh, 0, "ask", CAR1, "30", "--interval", "0.05", "--timeout", "1")
    assert '"ok": true' in asker.stdout.readline()
    mesh.planners[CAR1].send_signal(signal.SIGSTOP)
    time.sleep(FROZEN_S)
    mesh.planners[CAR1].send_signal(signal.SIGKILL)
    answers = lines(asker, timeout=60)
    assert answers[-1] == {"asked": 30, "answered": 30}, answers
    assert all(a["paths"] >= 1 for a in answers[:-1]), answers  # on the map it caught up
    after = probe(mesh, 0, "ask", CAR1, "1")
    assert lines(after)[-1] == {"asked": 1, "answered": 1}  # only the restarted replica is left to answer


def far_map(mesh: Mesh, namespace: str) -> dict:
    """The far planner's map (host 1) as mopp/mesh_probe.py ``graph`` prints it."""
    return lines(probe(mesh, 1, "graph", namespace), timeout=30)[-1]


def fleet_keyframes(mesh: Mesh) -> int:
    """How many of car1's keyframes the fleet service on host 1 holds (mopp/mesh_probe.py ``summary``)."""
    summary = lines(probe(mesh, 1, "summary", FLEET), timeout=30)[-1]
    return (summary.get("vehicles") or {}).get("car1", {}).get("keyframes", 0)


@pytest.mark.slow
@pytest.mark.parametrize(("silent_s", "recovered_by"), [(6.0, "caught up"), (10.0, "behind the peer")])
def test_a_link_back_whose_catch_up_goes_unanswered_still_ends_with_the_vehicles_map(tmp_path, silent_s,
                                                                                   recovered_by):
    """Host 0's link down 12 s (past Zenoh's 10 s lease) while the vehicle publishes 8 keyframes and counts; when
    it comes back, the far planner's liveliness-triggered catch-up gets no answer (the feed stays silent
    ``silent_s``: a SLAM too busy to answer, or whose queryable is not routed yet). The feed declares no token of
    its own, so no vehicle liveliness tells the far side that anything was lost; only the router's put comes
    back, and it triggers that one unanswered catch-up: before the fix the far map kept 12 of 20 keyframes for
    good. Now it must end equal to the vehicle's: a 6 s silence is outlasted by the catch-up asked again (0.5, 1,
    2, 4 s), a 10 s one by the planner's digest check (``slam/graph?digest``, every 2 s here), which finds its
    copy behind. A fleet service on the far host too (``--vehicles car1``) must end with all 20 keyframes: it
    catches up a vehicle when that vehicle's SLAM token returns, and the feed has none, so in both cases only the
    fleet's own digest check can bring back the 8 it missed."""
    if reason := why_no_netns():
        pytest.skip(f"no network namespaces here: {reason}")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(Path.cwd()), os.environ.get("PYTHONPATH")])))
    with Mesh(2) as mesh:
        mesh.env = env

        def start(host: int, name: str, argv: list[str]) -> subprocess.Popen:
            return mesh.popen_logged(host, argv, tmp_path / f"{name}.log", env)

        for host in mesh.hosts:
            start(host.index, f"router{host.index}", mesh.router_argv(host, sys.executable, [CAR1]))
        start(1, "planner", [sys.executable, "-m", "services.planner", "--connect", mesh.hosts[1].local_endpoint,
                             "--namespace", CAR1, "--check-interval", "2"])
        start(1, "fleet", [sys.executable, "-m", "services.fleet", "--connect", mesh.hosts[1].local_endpoint,
                           "--namespace", FLEET, "--vehicles", "car1", "--check-interval", "2"])
        for name in ("router0", "router1", "planner", "fleet"):
            wait_ready(tmp_path / f"{name}.log")
        feed = probe(mesh, 0, "feed", CAR1, "--frames", "0", "--later", "8", "--later-at", "4",
                     "--unanswered-after-return", str(silent_s))
        deadline = time.monotonic() + 30
        while len(far_map(mesh, CAR1).get("keyframes", [])) < 12:  # the first 12 keyframes came live
            assert time.monotonic() < deadline, far_map(mesh, CAR1)
            time.sleep(0.5)
        mesh.set_link(0, up=False)
        time.sleep(12.0)  # the 8 later keyframes go out 4 s into it, and the lease expires
        assert len(far_map(mesh, CAR1)["keyframes"]) == 12  # the link is really gone
        mesh.set_link(0, up=True)
        deadline = time.monotonic() + 30  # the silence, the retries (7.5 s) or two digest checks fit well inside
        while (far := far_map(mesh, CAR1)).get("keyframes") != list(range(20)) or len(far["counted"]) != 19:
            assert time.monotonic() < deadline, (far, (tmp_path / "planner.log").read_text()[-3000:])
            time.sleep(1.0)
        while fleet_keyframes(mesh) != 20:
            assert time.monotonic() < deadline, (tmp_path / "fleet.log").read_text()[-3000:]
            time.sleep(1.0)
        assert "behind the peer" in (tmp_path / "fleet.log").read_text()
        feed.terminate()
        fed = lines(feed)
        assert fed[-1]["unanswered"] >= 1, fed  # the silence really met a catch-up
        assert fed[-1]["keyframes"] == 20, fed
        log = (tmp_path / "planner.log").read_text()
        assert recovered_by in log.split("catch-up got no answer", 1)[-1], log[-3000:]  # after the silence began
