"""Benchmark: one vehicle on a real two-router mesh (two network namespaces): traffic, a link-down fault, a
planner replica killed with -9.

Host 0 is the vehicle ``mopp/car1``: its router, the real SLAM and detector, and the replay of a real drive
(default: the KITTI raw street of ../shared, 200 frames). Host 1 is the far host: its router (meshed with
host 0's over their veth links, ``--mesh-interface eth0``), a planner of ``mopp/car1`` that gets the map
only over the mesh, and a subscriber to everything under ``mopp/car1/**`` (it asks for the camera frames
too: the mesh router must refuse them).

1. **Traffic**: the replay at 10 Hz (``--rate 1``); host 0's link counters (``/sys/class/net/eth0/
   statistics``, rx + tx) over the drive, in kB/s. Target: < 50 kB/s with no images.
2. **Link down**: a fresh vehicle, the replay slower (``--fault-rate``, so that the drive outlasts the
   outage), host 0's link down for ``--outage`` s (default 30) from 10 s after the replay started. After the
   drive, the far planner's map (keyframes, counted edges, loops) is compared with the vehicle's own SLAM and
   detector snapshots, and once inside the outage.
3. **Replica kill**: a second planner of ``mopp/car1`` on host 0 (``--replica``, catching up from the
   vehicle); ``--queries`` plan queries from host 1 while the host-1 replica is frozen (SIGSTOP, longer than
   a query may wait) and killed with -9. Every query must be answered.

Usage (root, for ``ip netns``): ``python -m bench.bench_mesh [--frames 200] [--outage 30]``
Writes ``bench/results/mesh-2026-12-22.md`` (``--out``) and prints the same tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from mopp.mesh import Mesh, why_no_netns

CAR = "mopp/car1"
REPO = Path(__file__).resolve().parents[1]
FRAME_BYTES = 2 * 1242 * 375  # one grey stereo pair of the KITTI raw street, what crossing would cost


def cpu_name() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.machine()
    names = [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")]
    return names[0] if names else platform.machine()


def default_source() -> Path | None:
    root = os.environ.get("MOPP_SHARED")
    path = Path(root or REPO.parent / "shared") / "data" / "kitti-raw-0926" / "sequences" / "r0926"
    return path if path.is_dir() else None


class Run:
    """A mesh of two hosts with the vehicle's services on host 0 and the far planner on host 1."""

    def __init__(self, mesh: Mesh, logs: Path, source: Path, frames: int) -> None:
        self.mesh, self.logs, self.source, self.frames = mesh, logs, source, frames
        logs.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ, PYTHONPATH=str(REPO))
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, host: int, name: str, argv: list[str]) -> subprocess.Popen:
        process = self.mesh.popen_logged(host, argv, self.logs / f"{name}.log", self.env)
        self.procs[name] = process
        return process

    def service(self, host: int, name: str, module: str, *extra: str) -> subprocess.Popen:
        return self.start(host, name, [sys.executable, "-m", module, "--connect", "tcp/127.0.0.1:7447",
                                       "--namespace", CAR, *extra])

    def mark(self, text: str) -> None:
        """One line in the run's events.log, with the wall-clock time the services' logs and alive-far.log use."""
        with open(self.logs / "events.log", "a") as out:
            out.write(f"{time.time():.3f} {text}\n")

    def wait_ready(self, name: str, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        log = self.logs / f"{name}.log"
        while time.monotonic() < deadline:
            if " ready" in log.read_text(errors="replace"):
                return
            if self.procs[name].poll() is not None:
                raise SystemExit(f"{name} exited:\n{log.read_text(errors='replace')[-2000:]}")
            time.sleep(0.2)
        raise SystemExit(f"{name} not ready after {timeout} s")

    def probe(self, host: int, *args: str, timeout: float = 120.0) -> list[dict]:
        out = subprocess.run(["ip", "netns", "exec", self.mesh.hosts[host].netns, sys.executable, "-m",
                              "mopp.mesh_probe", *args], env=self.env, capture_output=True, text=True,
                             timeout=timeout).stdout
        return [json.loads(line) for line in out.splitlines() if line.startswith("{")]

    def bring_up(self) -> None:
        for host in self.mesh.hosts:
            self.start(host.index, f"router{host.index}", self.mesh.router_argv(host, sys.executable, [CAR]))
        for host in self.mesh.hosts:
            self.wait_ready(f"router{host.index}")
        self.service(0, "slam", "services.slam")
        self.service(0, "detector", "services.detector")
        self.service(1, "planner-far", "services.planner")
        for name in ("slam", "detector", "planner-far"):
            self.wait_ready(name)
        watcher = [sys.executable, "-m", "mopp.mesh_probe", "watch", f"{CAR}/**", "3600", "--idle", "3600"]
        self.procs["watcher"] = self.mesh.popen(1, watcher, env=self.env, stdout=subprocess.PIPE, text=True)
        # what the far host sees of the vehicle's liveliness (alive-far.log): the evidence of a fault's catch-up
        self.start(1, "alive-far", [sys.executable, "-m", "mopp.mesh_probe", "alive", f"{CAR}/alive/*"])

    def drive(self, rate: float, during=None) -> float:
        """Replay the drive at ``rate``; ``during(elapsed)`` is called every 0.5 s. Returns the drive's seconds."""
        started = time.monotonic()
        self.samples: list[tuple[float, int]] = []  # (seconds since the replay started, rx + tx bytes so far)
        replay = self.service(0, "replay", "services.replay", "--source", str(self.source), "--end",
                              str(self.frames), "--rate", str(rate), "--no-progress", "--wait-for", "slam,detector")
        while replay.poll() is None:
            if during:
                during(time.monotonic() - started)
            rx, tx = self.mesh.link_bytes(0)
            self.samples.append((time.monotonic() - started, rx + tx))
            time.sleep(0.5)
        if replay.returncode != 0:
            raise SystemExit(f"replay failed:\n{(self.logs / 'replay.log').read_text()[-2000:]}")
        return time.monotonic() - started

    def settled_maps(self, timeout: float = 120.0) -> tuple[dict, dict]:
        """The vehicle's own snapshot and the far planner's map, once they agree or ``timeout`` passed."""
        deadline = time.monotonic() + timeout
        while True:
            truth = self.probe(0, "snapshot", CAR)[-1]
            far = self.probe(1, "graph", CAR)[-1]
            if same_map(truth, far) or time.monotonic() > deadline:
                return truth, far
            time.sleep(2.0)


def traffic(run: Run) -> dict:
    rx0, tx0 = run.mesh.link_bytes(0)
    seconds = run.drive(1.0)
    time.sleep(3.0)  # the last optimisations and counts
    rx1, tx1 = run.mesh.link_bytes(0)
    truth, far = run.settled_maps(60.0)
    watcher = run.procs["watcher"]
    watcher.terminate()  # it prints what reached the far host, by key
    out, _ = watcher.communicate(timeout=30)
    seen = [json.loads(line) for line in out.splitlines() if line.startswith('{"seen"')]
    return {"seconds": seconds, "rx": rx1 - rx0, "tx": tx1 - tx0, "truth": truth, "far": far,
            "samples": run.samples, "far_bytes": seen[-1]["payload_bytes"] if seen else {}}


def link_down(run: Run, rate: float, outage_s: float, at_s: float = 10.0) -> dict:
    events: list[str] = []
    inside: dict = {}

    def during(elapsed: float) -> None:
        if len(events) == 1 and not inside and elapsed >= at_s + outage_s - 8.0:
            # the far map inside the outage, against the vehicle's: the link is really gone
            inside.update(truth=run.probe(0, "snapshot", CAR)[-1], far=run.probe(1, "graph", CAR)[-1])
        if elapsed >= at_s and not events:
            run.mesh.set_link(0, up=False)
            events.append(f"down at {elapsed:.1f} s")
            run.mark(f"link down at {elapsed:.1f} s")
        elif events and len(events) == 1 and elapsed >= at_s + outage_s:
            run.mesh.set_link(0, up=True)
            events.append(f"up at {elapsed:.1f} s")
            run.mark(f"link up at {elapsed:.1f} s")

    seconds = run.drive(rate, during)
    if len(events) == 1:  # the drive ended inside the outage: keep the link down the full time anyway
        time.sleep(max(0.0, at_s + outage_s - seconds))
        run.mesh.set_link(0, up=True)
        events.append(f"up after the drive, {at_s + outage_s:.1f} s")
    started = time.monotonic()
    truth, far = run.settled_maps(120.0)
    return {"seconds": seconds, "events": events, "truth": truth, "far": far, "inside": inside,
            "samples": run.samples, "outage": (at_s, at_s + outage_s),
            "settle_s": time.monotonic() - started}


def replica_kill(run: Run, queries: int) -> dict:
    run.service(0, "planner-near", "services.planner", "--replica")
    run.wait_ready("planner-near")
    time.sleep(3.0)  # its catch-up from the vehicle's snapshots
    goal = run.probe(0, "graph", CAR)[-1]["keyframes"][-1]
    argv = ["ip", "netns", "exec", run.mesh.hosts[1].netns, sys.executable, "-m", "mopp.mesh_probe", "ask", CAR,
            str(queries), "--interval", "0.05", "--timeout", "1", "--goal", str(goal)]
    asker = subprocess.Popen(argv, env=run.env, stdout=subprocess.PIPE, text=True)
    first = asker.stdout.readline() if asker.stdout else ""
    far = run.procs["planner-far"]
    far.send_signal(signal.SIGSTOP)  # frozen with a query in hand, for longer than a query may wait
    time.sleep(2.0)
    far.send_signal(signal.SIGKILL)
    out, _ = asker.communicate(timeout=300)
    answers = [json.loads(line) for line in [first, *out.splitlines()] if line.startswith("{")]
    latencies = [a["s"] for a in answers if "s" in a and a.get("ok")]
    return {"summary": answers[-1], "failed": [a for a in answers if a.get("ok") is False],
            "median_s": statistics.median(latencies) if latencies else None,
            "max_s": max(latencies) if latencies else None}


def plot(series: dict[str, dict], path: Path) -> None:
    """kB/s on host 0's link over each drive (from the 0.5 s samples), the outage shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for label, result in series.items():
        samples = result["samples"]
        times = [(a[0] + b[0]) / 2 for a, b in zip(samples, samples[1:], strict=False)]
        rates = [(b[1] - a[1]) / max(1e-3, b[0] - a[0]) / 1000 for a, b in zip(samples, samples[1:], strict=False)]
        ax.plot(times, rates, label=label)
        if "outage" in result:
            ax.axvspan(*result["outage"], color="0.85", label=f"link down ({label})")
    ax.axhline(50, color="red", linestyle="--", linewidth=1, label="target 50 kB/s")
    ax.set_xlabel("seconds since the replay started")
    ax.set_ylabel("host 0 veth rx+tx, kB/s")
    ax.set_yscale("symlog", linthresh=1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def same_map(truth: dict, far: dict) -> bool:
    """The far planner's map has exactly the vehicle's keyframes, counted edges and loops."""
    return all(truth.get(key) == far.get(key) for key in ("keyframes", "counted", "loops"))


def compare(truth: dict, far: dict) -> str:
    if "keyframes" not in far:
        return "the far planner did not answer"
    parts = []
    for key in ("keyframes", "counted", "loops"):
        a, b = truth.get(key, []), far.get(key, [])
        parts.append(f"{key} {len(b)}/{len(a)}{'' if a == b else ' DIFFER'}")
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", type=Path, default=default_source(), help="a KITTI-layout sequence folder")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--outage", type=float, default=30.0, help="seconds the vehicle's link is down")
    parser.add_argument("--fault-rate", type=float, default=0.4, help="replay rate of the fault run (1 = 10 Hz)")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=1, help="fault (and replica) runs, each on a fresh mesh")
    parser.add_argument("--skip", default="", help="comma-separated parts to skip: traffic,fault,replica")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "mesh-2026-12-22.md")
    parser.add_argument("--logs", type=Path, default=Path("/tmp/mopp-bench-mesh"))
    args = parser.parse_args(argv)
    if reason := why_no_netns():
        print(f"bench_mesh: no network namespaces here: {reason}", file=sys.stderr)
        return 2
    if args.source is None or not args.source.is_dir():
        print("bench_mesh: no drive to replay (give --source ROOT/sequences/NN)", file=sys.stderr)
        return 2
    skip = set(args.skip.split(","))
    args.logs.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    skipping = f"--skip {args.skip} " if args.skip else ""
    repeat = f" --repeat {args.repeat}" if args.repeat > 1 else ""
    lines = ["# Mesh: one vehicle on a two-router mesh (network namespaces)", "",
             f"`python -m bench.bench_mesh {skipping}--frames {args.frames} --outage {args.outage:g} --fault-rate "
             f"{args.fault_rate:g} --queries {args.queries}{repeat}` (root), drive `{args.source.name}` ({args.frames} "
             f"frames), {cpu_name()}, {os.cpu_count()} CPUs, load average at "
             f"start {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (the machine is shared).", ""]
    series: dict[str, dict] = {}
    # Each drive gets a fresh mesh and vehicle: SLAM takes a sequence once (a second replay of the same drive
    # is not a new drive).
    if "traffic" not in skip:
        with Mesh(2) as mesh:
            run = Run(mesh, args.logs / "traffic", args.source, args.frames)
            run.bring_up()
            t = traffic(run)
            series["10 Hz drive"] = t
            # Per second of driving (frames / 10 Hz): every byte of the whole window (replay start-up, the
            # drive, SLAM's and the detector's last messages after it) is charged to the drive's 20 s.
            driving_s = args.frames / 10.0
            kbps = (t["rx"] + t["tx"]) / driving_s / 1000
            frames_kbps = args.frames * FRAME_BYTES / driving_s / 1000
            lines += ["## Traffic at 10 Hz (replay --rate 1), host 0's veth link", "",
                      "| drive s | window s | rx kB | tx kB | kB/s (rx+tx per driving second) | target | "
                      "frames, had they crossed |", "|---|---|---|---|---|---|---|",
                      f"| {driving_s:.1f} | {t['seconds'] + 3:.1f} | {t['rx'] / 1000:.1f} | {t['tx'] / 1000:.1f} | "
                      f"**{kbps:.1f}** | < 50 | {frames_kbps:,.0f} kB/s (computed: {args.frames} x {FRAME_BYTES} B) |",
                      "", "The window runs from the replay's start to 3 s after it exited; all its bytes are charged "
                      "to the driving seconds.", "",
                      f"Far planner's map against the vehicle's own: {compare(t['truth'], t['far'])}.", "",
                      "Payload bytes that reached the far host's subscriber to everything of the vehicle, by key: "
                      + (", ".join(f"{k} {v / 1000:.1f} kB" for k, v in sorted(t["far_bytes"].items())) or "none")
                      + ".", ""]
            print("\n".join(lines[-12:]), flush=True)
    equal = 0
    for attempt in range(args.repeat if not {"fault", "replica"} <= skip else 0):
        with Mesh(2) as mesh:  # each fault run on a fresh mesh and vehicle
            logs = args.logs / ("fault" if args.repeat == 1 else f"fault-{attempt + 1}")
            run = Run(mesh, logs, args.source, args.frames)
            run.bring_up()
            if args.repeat > 1:
                lines += [f"### Fault run {attempt + 1} of {args.repeat} (logs {logs})", ""]
            fault = run_fault_and_replica(run, args, skip, lines)
            if fault:
                equal += same_map(fault["truth"], fault["far"])
                series[f"{args.fault_rate:g}x drive, link down {args.outage:g} s"
                       + (f" (run {attempt + 1})" if args.repeat > 1 else "")] = fault
    if args.repeat > 1 and "fault" not in skip:
        lines += [f"**Far map equal to the vehicle's after the fault in {equal} of {args.repeat} runs.**", ""]
        print(lines[-2], flush=True)
    if series:
        picture = args.out.with_suffix(".png")
        plot(series, picture)
        lines += [f"![host 0's mesh traffic over the drives]({picture.name})", ""]
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")
    return 0


def run_fault_and_replica(run: Run, args: argparse.Namespace, skip: set[str], lines: list[str]) -> dict | None:
    f = None
    if "fault" not in skip:
        f = link_down(run, args.fault_rate, args.outage)
        lines += [f"## Link down {args.outage:g} s mid-drive (replay --rate {args.fault_rate:g})", "",
                  f"Drive {f['seconds']:.1f} s (replay start to exit); link {', '.join(f['events'])}; the far map "
                  f"matched {f['settle_s']:.1f} s after the drive.", "",
                  f"Far planner's map against the vehicle's own after the fault: {compare(f['truth'], f['far'])}.", ""]
        if f["inside"]:
            inside = compare(f["inside"]["truth"], f["inside"]["far"])
            lines += [f"Inside the outage (8 s before the link came back): {inside}.", ""]
        print("\n".join(lines[-8:]), flush=True)
    else:
        run.drive(1.0)  # the replicas need a map
    if "replica" not in skip:
        r = replica_kill(run, args.queries)
        lines += ["## Planner replica killed with -9 (frozen 2 s first, query timeout 1 s)", "",
                  "| asked | answered | failed | median s | max s |", "|---|---|---|---|---|",
                  f"| {r['summary'].get('asked')} | {r['summary'].get('answered')} | {len(r['failed'])} | "
                  f"{r['median_s']:.3f} | {r['max_s']:.3f} |", ""]
        print("\n".join(lines[-6:]), flush=True)
    return f


if __name__ == "__main__":
    raise SystemExit(main())
