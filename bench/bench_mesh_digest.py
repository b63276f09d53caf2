"""Benchmark: what the far planner's digest checks cost on a vehicle's mesh link (docs/mesh.md, "A link back
without a catch-up").

Two hosts (network namespaces) with a router each; host 0 runs mopp/mesh_probe.py's feed (a vehicle's SLAM and
detector snapshots, answering ``?digest`` as they do), host 1 a planner of ``mopp/car1``. Nothing else is sent,
so host 0's veth bytes (rx + tx) over ``--seconds`` are the digest checks plus Zenoh's keep-alives; the same
window with ``--check-interval 0`` (checks off) is the keep-alive baseline, and the difference is the checks.

With ``--fleet`` host 1 also runs a fleet service (``--vehicles car1``) checking the same two digests at the same
interval: the cost of a far planner and a far fleet together.

Usage (root, for ``ip netns``): ``python -m bench.bench_mesh_digest [--seconds 60] [--interval 5] [--fleet]``;
prints one JSON line per setting.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mopp.mesh import Mesh, why_no_netns

CAR = "mopp/car1"
REPO = Path(__file__).resolve().parents[1]


def wait_ready(log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while " ready" not in (log.read_text(errors="replace") if log.exists() else ""):
        if time.monotonic() > deadline:
            raise SystemExit(f"{log.name} not ready after {timeout} s")
        time.sleep(0.2)


def measure(interval: float, seconds: float, logs: Path, fleet: bool = False) -> dict:
    """Host 0's link bytes per second over ``seconds`` with the far planner checking every ``interval`` s."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    logs.mkdir(parents=True, exist_ok=True)
    with Mesh(2) as mesh:
        def start(host: int, name: str, argv: list[str]) -> subprocess.Popen:
            return mesh.popen_logged(host, argv, logs / f"{name}.log", env)

        for host in mesh.hosts:
            start(host.index, f"router{host.index}", mesh.router_argv(host, sys.executable, [CAR]))
        start(1, "planner", [sys.executable, "-m", "services.planner", "--connect", mesh.hosts[1].local_endpoint,
                             "--namespace", CAR, "--check-interval", str(interval)])
        names = ["router0", "router1", "planner"]
        if fleet:
            start(1, "fleet", [sys.executable, "-m", "services.fleet", "--connect", mesh.hosts[1].local_endpoint,
                               "--namespace", "mopp/fleet", "--vehicles", "car1", "--check-interval", str(interval)])
            names.append("fleet")
        for name in names:
            wait_ready(logs / f"{name}.log")
        start(0, "feed", [sys.executable, "-m", "mopp.mesh_probe", "feed", CAR, "--frames", "0"])
        time.sleep(10.0)  # the feed's map crossed, the first checks ran
        rx0, tx0 = mesh.link_bytes(0)
        time.sleep(seconds)
        rx1, tx1 = mesh.link_bytes(0)
    behind = sum((logs / f"{name}.log").read_text(errors="replace").count("behind the peer")
                 for name in ("planner", "fleet") if (logs / f"{name}.log").exists())
    return {"check_interval_s": interval, "fleet": fleet, "seconds": seconds, "rx": rx1 - rx0, "tx": tx1 - tx0,
            "bytes_per_s": round((rx1 - rx0 + tx1 - tx0) / seconds, 1), "catch_ups_behind": behind}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--interval", type=float, default=5.0, help="the planner's --check-interval")
    parser.add_argument("--logs", type=Path, default=Path("/tmp/mopp-bench-mesh-digest"))
    parser.add_argument("--fleet", action="store_true", help="a far fleet service checking too")
    args = parser.parse_args(argv)
    if reason := why_no_netns():
        print(f"bench_mesh_digest: no network namespaces here: {reason}", file=sys.stderr)
        return 2
    results = [measure(interval, args.seconds, args.logs / f"check-{interval:g}", args.fleet)
               for interval in (0.0, args.interval)]
    for result in results:
        print(json.dumps(result), flush=True)
    cost = results[1]["bytes_per_s"] - results[0]["bytes_per_s"]
    print(json.dumps({"digest_checks_bytes_per_s": round(cost, 1), "load": os.getloadavg()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
