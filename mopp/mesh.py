"""Hosts as Linux network namespaces: N "vehicles", each with one veth link to a shared switch.

A :class:`Mesh` makes, for a run of tests or a benchmark, one network namespace per host
(``<tag>-h<i>``, address ``10.<a>.<b>.<i+1>/24`` on its interface ``eth0``) and one switch namespace
(``<tag>-sw``) holding a bridge with the hosts' peer ends (``h<i>``). Traffic between hosts then crosses
only those veth links, so ``/sys/class/net/eth0/statistics`` inside a host counts exactly what that host
sent to and got from the others (its mesh traffic), and ``ip link set eth0 down`` cuts one host off.

Processes run inside a host with ``ip netns exec``. Everything the mesh made is removed by :meth:`close`
(also on a failure, by the context manager, and at interpreter exit): the processes still running in its
namespaces are killed (only ours: the namespaces are ours), then the namespaces, which takes their links.
A mesh whose process was killed with -9 is removed by the next one (:func:`remove_stale_meshes`).

``compose/mesh.sh`` does the same by hand for people who want to try a mesh in a shell.
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

MESH_PORT = 7447  # each host's router listens here on its own address (and on loopback for its services)
HOST_IFACE = "eth0"  # the host's end of its link to the switch, inside the host namespace


class MeshError(RuntimeError):
    """The mesh cannot be built here (no ``ip``, not root, namespaces not allowed); one line saying why."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``ip ARGS``; with ``check``, a failure is a MeshError naming the command and its message."""
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and result.returncode != 0:
        raise MeshError(f"`ip {' '.join(args)}` failed: {(result.stderr or result.stdout).strip()[:200]}")
    return result


def why_no_netns() -> str | None:
    """None when this process may make network namespaces and veth pairs, else the reason (one line)."""
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_SYS_ADMIN, CAP_NET_ADMIN)"
    probe = f"mopp-probe-{os.getpid()}"
    made = _ip("netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"`ip netns add` is not allowed here: {made.stderr.strip()[:160]}"
    try:
        veth = _ip("-n", probe, "link", "add", "p0", "type", "veth", "peer", "name", "p1", check=False)
        if veth.returncode != 0:
            return f"veth pairs are not allowed here: {veth.stderr.strip()[:160]}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


_STALE = re.compile(r"mopp(\d+)-(sw|h\d+)")


def remove_stale_meshes() -> list[str]:
    """Delete the namespaces of meshes whose process is gone (killed with -9: no clean-up ran); their names
    carry that process's pid (``mopp<pid>-h0``). Returns the names removed."""
    removed = []
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        name = line.split(" ", 1)[0]
        match = _STALE.fullmatch(name)
        if match is None or os.path.exists(f"/proc/{match.group(1)}"):
            continue
        Mesh._kill_all_in(name)
        _ip("netns", "del", name, check=False)
        removed.append(name)
    return removed


@dataclass
class Host:
    """One simulated host: its namespace, its address, and the processes started in it."""

    index: int
    netns: str
    address: str
    processes: list[subprocess.Popen] = field(default_factory=list)

    @property
    def router_endpoint(self) -> str:
        """Where the other hosts' routers reach this host's router."""
        return f"tcp/{self.address}:{MESH_PORT}"

    @property
    def local_endpoint(self) -> str:
        """Where this host's own services reach its router (loopback: never on the mesh interface)."""
        return f"tcp/127.0.0.1:{MESH_PORT}"


class Mesh:
    """``n`` hosts on one switch; use as a context manager (see the module docstring)."""

    def __init__(self, n: int, tag: str | None = None) -> None:
        if not 1 <= n <= 200:
            raise ValueError(f"a mesh has 1 to 200 hosts, not {n}")
        self.tag = tag or f"mopp{os.getpid()}"
        # Two octets from the tag's pid keep concurrent meshes (several test runs) on different subnets.
        pid = os.getpid()
        self.subnet = f"10.{200 + pid % 50}.{(pid // 50) % 250}"
        self.switch = f"{self.tag}-sw"
        self.hosts = [Host(i, f"{self.tag}-h{i}", f"{self.subnet}.{i + 1}") for i in range(n)]
        self._made: list[str] = []

    # --- building and removing ----------------------------------------------------------------

    def __enter__(self) -> Mesh:
        try:
            self.build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def build(self) -> None:
        if reason := why_no_netns():
            raise MeshError(reason)
        atexit.register(self.close)
        remove_stale_meshes()
        self._add_netns(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for host in self.hosts:
            self._add_netns(host.netns)
            peer = f"h{host.index}"
            _ip("-n", host.netns, "link", "add", HOST_IFACE, "type", "veth", "peer", "name", peer,
                "netns", self.switch)
            _ip("-n", self.switch, "link", "set", peer, "master", "br0")
            _ip("-n", self.switch, "link", "set", peer, "up")
            _ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", HOST_IFACE)
            _ip("-n", host.netns, "link", "set", HOST_IFACE, "up")
            _ip("-n", host.netns, "link", "set", "lo", "up")

    def _add_netns(self, name: str) -> None:
        _ip("netns", "del", name, check=False)  # a namespace left by a run killed with -9
        _ip("netns", "add", name)
        self._made.append(name)

    def close(self) -> None:
        """Kill what runs in the namespaces, then delete them (their links go with them). Idempotent."""
        for host in self.hosts:
            for process in host.processes:
                if process.poll() is None:
                    process.kill()
        for name in self._made:
            self._kill_all_in(name)
        for name in reversed(self._made):
            _ip("netns", "del", name, check=False)
        self._made.clear()

    @staticmethod
    def _kill_all_in(netns: str) -> None:
        """SIGKILL every process still in ``netns`` (ours: it is a namespace this mesh made)."""
        for _ in range(20):
            pids = [int(p) for p in _ip("netns", "pids", netns, check=False).stdout.split()]
            if not pids:
                return
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.05)

    # --- running things in a host --------------------------------------------------------------

    def popen(self, host: Host | int, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` inside ``host``'s namespace (kept, so that :meth:`close` kills it)."""
        host = self.hosts[host] if isinstance(host, int) else host
        process = subprocess.Popen(["ip", "netns", "exec", host.netns, *argv], **kwargs)
        host.processes.append(process)
        return process

    def popen_logged(self, host: Host | int, argv: Sequence[str], log: Path, env: Mapping[str, str] | None = None
                     ) -> subprocess.Popen:
        """:meth:`popen` with stdout and stderr written to the file ``log`` (the tests' and benches' services)."""
        with open(log, "w") as out:  # the child keeps its own descriptor
            return self.popen(host, argv, env=env, stdout=out, stderr=subprocess.STDOUT)

    def run(self, host: Host | int, argv: Sequence[str], timeout: float = 20.0) -> subprocess.CompletedProcess:
        host = self.hosts[host] if isinstance(host, int) else host
        return subprocess.run(["ip", "netns", "exec", host.netns, *argv], capture_output=True, text=True,
                              timeout=timeout)

    # --- the links ----------------------------------------------------------------------------

    def link_bytes(self, host: Host | int) -> tuple[int, int]:
        """(rx, tx) bytes so far on ``host``'s link to the switch, from the kernel's counters."""
        host = self.hosts[host] if isinstance(host, int) else host
        out = self.run(host, ["cat", f"/sys/class/net/{HOST_IFACE}/statistics/rx_bytes",
                              f"/sys/class/net/{HOST_IFACE}/statistics/tx_bytes"]).stdout.split()
        return int(out[0]), int(out[1])

    def set_link(self, host: Host | int, up: bool) -> None:
        """Take ``host``'s link up or down (the fault: the vehicle drives out of range)."""
        host = self.hosts[host] if isinstance(host, int) else host
        _ip("-n", host.netns, "link", "set", HOST_IFACE, "up" if up else "down")
        if up:  # the address goes with the link's carrier on some kernels: put it back if it is gone
            shown = _ip("-n", host.netns, "-4", "addr", "show", "dev", HOST_IFACE).stdout
            if host.address not in shown:
                _ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", HOST_IFACE)

    def router_argv(self, host: Host | int, python: str, namespaces: Sequence[str]) -> list[str]:
        """``mopp router`` for ``host``: listens on loopback and its mesh address, connects to the hosts before
        it (one link per pair), and keeps images off the mesh interface (shared/mesh_policy.py)."""
        host = self.hosts[host] if isinstance(host, int) else host
        # One listener on every address, as on a real host (compose/mesh/): the services' links then come in on
        # loopback, the other routers' on eth0, and only eth0 is the mesh interface.
        argv = [python, "-m", "shared.router", "--listen", f"tcp/0.0.0.0:{MESH_PORT}", "--mesh-interface", HOST_IFACE,
                "--namespace", ",".join(namespaces)]
        for other in self.hosts[:host.index]:
            argv += ["--connect", other.router_endpoint]
        return argv


def main(argv: list[str] | None = None) -> int:
    """``python -m mopp.mesh up N``: a mesh of N hosts with a router each, until Ctrl-C (compose/mesh.sh)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="python -m mopp.mesh", description=main.__doc__)
    parser.add_argument("hosts", type=int, help="how many hosts (network namespaces)")
    from shared.keys import PREFIX

    parser.add_argument("--namespace", default=",".join(f"{PREFIX}/{name}" for name in ("car1", "car2", "fleet")),
                        help="comma-separated namespaces the routers declare themselves in")
    parser.add_argument("--tag", default="mopp-mesh", help="name prefix of the namespaces (default %(default)s)")
    args = parser.parse_args(argv)
    try:
        with Mesh(args.hosts, tag=args.tag) as mesh:
            for host in mesh.hosts:
                mesh.popen(host, mesh.router_argv(host, sys.executable, args.namespace.split(",")))
                print(f"host {host.index}: netns {host.netns}, address {host.address}, router "
                      f"{host.router_endpoint}; run in it: ip netns exec {host.netns} mopp ...", flush=True)
            print("Ctrl-C removes the mesh", flush=True)
            # blocked only now, after the routers started (children inherit the mask), then waited for
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
            signal.sigwait({signal.SIGINT, signal.SIGTERM})
    except (MeshError, ValueError) as exc:
        print(f"mopp mesh: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = ["HOST_IFACE", "MESH_PORT", "Host", "Mesh", "MeshError", "main", "remove_stale_meshes", "why_no_netns"]

if __name__ == "__main__":
    raise SystemExit(main())
