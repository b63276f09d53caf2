"""Benchmark: two vehicles and the fleet service on a three-host router mesh (network namespaces).

Hosts 0 and 1 are the vehicles ``mopp/car1`` and ``mopp/car2`` (each its router, real SLAM and detector and a
replay); they drive overlapping parts of one real street (default: the KITTI raw street r0926, car1 frames
0-129, car2 frames 70-199, so frames 70-129 are driven by both). Host 2 runs the fleet service
(services/fleet) and a planner of ``mopp/fleet``: the vehicles' keyframes, descriptors, counts and the fleet's
verification queries cross the mesh; camera frames do not (``--mesh-interface``).

Two drives at the same ``--rate`` (default 0.3, so that a drive outlasts the outage): without a fault, and with
car1's link down ``--outage`` s (default 30) from 10 s in. Reported for each: every vehicle's mesh traffic
(its veth, rx + tx, per driving second), and the merged map on host 2 against the vehicles' own maps (every
keyframe of each vehicle in the merged map; fragments; inter-vehicle loops), from ``mopp/fleet/fleet/summary``
and ``mopp/fleet/graph``.

Usage (root): ``python -m bench.bench_mesh_fleet [--rate 0.3] [--outage 30]``
Writes ``bench/results/mesh-fleet-2026-12-22.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench.bench_mesh import REPO, cpu_name, default_source
from mopp.mesh import Mesh, why_no_netns
from shared.keys import fleet_namespace, vehicle_namespace

VEHICLES = {"car1": (0, 130), "car2": (70, 200)}  # frames [start, end) of each vehicle's drive


class FleetMesh:
    """The vehicles on hosts 0..n-1, the fleet service and its planner on host n."""

    def __init__(self, mesh: Mesh, logs: Path, source: Path) -> None:
        self.mesh, self.logs, self.source = mesh, logs, source
        logs.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONPATH=str(REPO))
        self.procs: dict[str, subprocess.Popen] = {}
        self.spaces = [vehicle_namespace(v) for v in VEHICLES] + [fleet_namespace()]

    def start(self, host: int, name: str, argv: list[str]) -> subprocess.Popen:
        self.procs[name] = self.mesh.popen_logged(host, argv, self.logs / f"{name}.log", self.env)
        return self.procs[name]

    def service(self, host: int, name: str, module: str, namespace: str, *extra: str) -> subprocess.Popen:
        return self.start(host, name, [sys.executable, "-m", module, "--connect", "tcp/127.0.0.1:7447",
                                       "--namespace", namespace, *extra])

    def wait_ready(self, name: str, timeout: float = 400.0) -> None:
        deadline = time.monotonic() + timeout
        log = self.logs / f"{name}.log"
        while time.monotonic() < deadline:
            if " ready" in log.read_text(errors="replace"):
                return
            if self.procs[name].poll() is not None:
                raise SystemExit(f"{name} exited:\n{log.read_text(errors='replace')[-2000:]}")
            time.sleep(0.2)
        raise SystemExit(f"{name} not ready after {timeout} s")

    def probe(self, host: int, *args: str) -> list[dict]:
        out = subprocess.run(["ip", "netns", "exec", self.mesh.hosts[host].netns, sys.executable, "-m",
                              "mopp.mesh_probe", *args], env=self.env, capture_output=True, text=True,
                             timeout=120).stdout
        return [json.loads(line) for line in out.splitlines() if line.startswith("{")]

    def bring_up(self) -> None:
        fleet_host = len(VEHICLES)
        for host in self.mesh.hosts:
            self.start(host.index, f"router{host.index}", self.mesh.router_argv(host, sys.executable, self.spaces))
        for index, vehicle in enumerate(VEHICLES):
            self.service(index, f"slam-{vehicle}", "services.slam", vehicle_namespace(vehicle))
            self.service(index, f"detector-{vehicle}", "services.detector", vehicle_namespace(vehicle))
        self.service(fleet_host, "fleet", "services.fleet", fleet_namespace(), "--vehicles", ",".join(VEHICLES))
        self.service(fleet_host, "planner-fleet", "services.planner", fleet_namespace())
        for name in list(self.procs):
            if not name.startswith("router"):
                self.wait_ready(name)

    def drive(self, rate: float, during=None) -> float:
        """Both vehicles' replays at once; ``during(elapsed)`` every 0.5 s; the drive's wall seconds."""
        started = time.monotonic()
        replays = [self.service(index, f"replay-{vehicle}", "services.replay", vehicle_namespace(vehicle),
                                "--source", str(self.source), "--start", str(first), "--end", str(end), "--rate",
                                str(rate), "--no-progress", "--wait-for", "slam,detector")
                   for index, (vehicle, (first, end)) in enumerate(VEHICLES.items())]
        while any(r.poll() is None for r in replays):
            if during:
                during(time.monotonic() - started)
            time.sleep(0.5)
        return time.monotonic() - started

    def merged(self) -> dict:
        """The merged map on the fleet host against the vehicles' own maps."""
        fleet_host = len(VEHICLES)
        own = {v: self.probe(i, "snapshot", vehicle_namespace(v))[-1] for i, v in enumerate(VEHICLES)}
        graph = self.probe(fleet_host, "graph", fleet_namespace())[-1]
        summary = self.probe(fleet_host, "summary", fleet_namespace())[-1]
        return {"own": own, "graph": graph, "summary": summary}


def fragments(vehicles: dict) -> str:
    """``car1+car2`` when one fragment holds both, ``car1 | car2`` while they stay apart."""
    groups: dict[str, list[str]] = {}
    for name, info in sorted(vehicles.items()):
        groups.setdefault(str(info.get("fragment")), []).append(name)
    return " | ".join("+".join(names) for names in groups.values()) or "none"


def run(mesh_logs: Path, source: Path, rate: float, outage_s: float | None) -> dict:
    with Mesh(len(VEHICLES) + 1) as mesh:
        fleet = FleetMesh(mesh, mesh_logs, source)
        fleet.bring_up()
        before = [mesh.link_bytes(i) for i in range(len(VEHICLES))]
        events: list[str] = []

        def during(elapsed: float) -> None:
            if outage_s is None:
                return
            if not events and elapsed >= 10.0:
                mesh.set_link(0, up=False)
                events.append(f"down at {elapsed:.1f} s")
            elif len(events) == 1 and elapsed >= 10.0 + outage_s:
                mesh.set_link(0, up=True)
                events.append(f"up at {elapsed:.1f} s")

        seconds = fleet.drive(rate, during)
        if len(events) == 1:
            mesh.set_link(0, up=True)
            events.append(f"up after the drive ({seconds:.1f} s)")
        time.sleep(3.0)
        after = [mesh.link_bytes(i) for i in range(len(VEHICLES))]
        deadline = time.monotonic() + 90.0
        while True:  # the fleet's catch-up and merges after the drive
            result = fleet.merged()
            complete = all(len(result["own"][v].get("keyframes", [])) == result["summary"].get("vehicles", {}).get(
                v, {}).get("keyframes") for v in VEHICLES)
            if complete or time.monotonic() > deadline:
                break
            time.sleep(3.0)
        result.update(seconds=seconds, events=events,
                      traffic=[(a[0] - b[0], a[1] - b[1]) for a, b in zip(after, before, strict=True)])
        return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path, default=default_source())
    parser.add_argument("--rate", type=float, default=0.3)
    parser.add_argument("--outage", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "mesh-fleet-2026-12-22.md")
    parser.add_argument("--logs", type=Path, default=Path("/tmp/mopp-bench-mesh-fleet"))
    args = parser.parse_args(argv)
    if reason := why_no_netns():
        print(f"bench_mesh_fleet: no network namespaces here: {reason}", file=sys.stderr)
        return 2
    if args.source is None:
        print("bench_mesh_fleet: no drive to replay (give --source ROOT/sequences/NN)", file=sys.stderr)
        return 2
    load = os.getloadavg()
    lines = ["# Mesh: two vehicles and the fleet service on three hosts (network namespaces)", "",
             f"`python -m bench.bench_mesh_fleet --rate {args.rate:g} --outage {args.outage:g}` (root); drive "
             f"`{args.source.name}`, {', '.join(f'{v} frames {a}-{b - 1}' for v, (a, b) in VEHICLES.items())}; "
             f"{cpu_name()}, {os.cpu_count()} CPUs, load average at start {load[0]:.1f} / {load[1]:.1f} / "
             f"{load[2]:.1f} (the machine is shared).", "",
             "| run | drive s | link | car1 kB/s | car2 kB/s | car1 kf own / merged | car2 kf own / merged | "
             "fragments | inter-vehicle loops |", "|---|---|---|---|---|---|---|---|---|"]
    for label, outage in (("no fault", None), (f"car1 link down {args.outage:g} s", args.outage)):
        r = run(args.logs / label.split()[0], args.source, args.rate, outage)
        vehicles = r["summary"].get("vehicles", {})
        driving = {v: (b - a) / 10.0 / args.rate for v, (a, b) in VEHICLES.items()}
        kbps = [(rx + tx) / driving[v] / 1000 for v, (rx, tx) in zip(VEHICLES, r["traffic"], strict=True)]
        kf = [f"{len(r['own'][v].get('keyframes', []))} / {vehicles.get(v, {}).get('keyframes')}" for v in VEHICLES]
        lines.append(f"| {label} | {r['seconds']:.1f} | {', '.join(r['events']) or 'up'} | {kbps[0]:.1f} | "
                     f"{kbps[1]:.1f} | {kf[0]} | {kf[1]} | {fragments(vehicles)} | {r['summary'].get('inter_loops')} |")
        print(lines[-1], flush=True)
        (args.logs / f"{label.split()[0]}-summary.json").write_text(json.dumps(r, indent=1, default=str))
    lines += ["", f"kB/s: the vehicle's veth rx + tx over the run, per driving second (frames / 10 Hz / rate "
              f"{args.rate:g}). Summaries: {args.logs}/*-summary.json.", ""]
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
