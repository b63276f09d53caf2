"""Bus configuration: where a MOPP process finds the Zenoh router, and how it behaves.

Precedence, lowest to highest: built-in defaults (client of ``tcp/127.0.0.1:7447``, multicast
scouting off, loopback only), a full Zenoh configuration file (``ZENOH_CONFIG`` or ``--config``),
``MOPP_ZENOH_CONNECT`` / ``MOPP_ZENOH_LISTEN`` (comma-separated endpoints), then the
``--connect`` / ``--listen`` command-line flags.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # Zenoh and the message schemas (numpy) load in to_zenoh: every --help builds these options
    import zenoh

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
ENV_CONNECT = "MOPP_ZENOH_CONNECT"
ENV_LISTEN = "MOPP_ZENOH_LISTEN"
ENV_CONFIG = "ZENOH_CONFIG"
# A mesh router waits this long (us) for room on a full link before it closes the link (Zenoh default 5 s): a far
# router that vanished must not hold the vehicle's own traffic for seconds; the link is opened again when it is back.
MESH_BLOCK_WAIT_US = 200_000


@dataclass
class BusConfig:
    """What a process needs to join the bus; :meth:`to_zenoh` builds the Zenoh configuration."""

    mode: str = "client"
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ROUTER])
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    # A client waits this long for its router at start-up (ms, -1 = forever); services use -1 so
    # that start order does not matter, CLI tools a short time so that they fail with a message.
    connect_timeout_ms: int = 5000
    # A mesh router (``mopp router --mesh-interface``): its links to the other hosts' routers use these
    # interfaces, and the vehicle-only keys never cross them (shared/mesh_policy.py).
    mesh_interfaces: list[str] = field(default_factory=list)

    def to_zenoh(self) -> zenoh.Config:
        import zenoh

        from shared.messages import MAX_MESSAGE_BYTES

        conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if not self.config_file:
            # The default sends discovery traffic off loopback; MOPP finds peers through the router.
            conf.insert_json5("scouting/multicast/enabled", "false")
            # Oversized messages are dropped by Zenoh before Python ever copies them.
            conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES + 4 * 1024 * 1024))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.mode == "client" or self.connect:
            conf.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.mode == "router" and self.connect:
            # A router meshed with others by explicit endpoints: no gossip, so it links to those addresses only
            # (gossip would hand it every locator the others listen on, loopback and container addresses too).
            conf.insert_json5("scouting/gossip/enabled", "false")
            # ... and it starts while the other hosts are away, linking to each when it comes (Zenoh retries).
            conf.insert_json5("connect/exit_on_failure", "false")
        if self.mesh_interfaces:
            from shared.mesh_policy import mesh_access_control

            # Zenoh hands large payloads to a session on the same machine through shared memory, around the
            # network: routers of two network namespaces on one machine (tests, bench) would then move
            # descriptors outside the links the mesh is measured on. A mesh router's traffic is network traffic.
            conf.insert_json5("transport/shared_memory/enabled", "false")

            conf.insert_json5("access_control", json.dumps(mesh_access_control(self.mesh_interfaces)))
            # A mesh link whose far router vanished (link down, lease not yet expired) fills up; a message sent
            # with congestion control "block" (keyframes, descriptors) then waits for room, and the router stops
            # forwarding the vehicle's own traffic meanwhile: Zenoh's default 5 s wait held the vehicle's SLAM
            # and detector ~10 s of a 30 s outage (docs/mesh.md, "A mesh link never stalls the vehicle").
            conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                              json.dumps(MESH_BLOCK_WAIT_US))
        return conf

    def describe(self) -> str:
        target = ",".join(self.listen if self.mode == "router" else self.connect) or "(none)"
        source = f" config={self.config_file}" if self.config_file else ""
        return f"mode={self.mode} {'listen' if self.mode == 'router' else 'connect'}={target}{source}"


def _split(text: str | None) -> list[str]:
    return [part.strip() for part in (text or "").split(",") if part.strip()]


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every MOPP command that joins the bus accepts."""
    group = parser.add_argument_group("bus")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint(s) to connect to (default {DEFAULT_ROUTER}; env {ENV_CONNECT})")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint(s) to listen on (env {ENV_LISTEN})")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help=f"a full Zenoh JSON5 configuration file (env {ENV_CONFIG})")


def bus_config_from_args(args: argparse.Namespace | None = None, *, mode: str = "client",
                         connect_timeout_ms: int = 5000) -> BusConfig:
    """Combine defaults, environment and flags into a BusConfig (see the module docstring)."""
    env = os.environ
    config_file = getattr(args, "zenoh_config", None) or env.get(ENV_CONFIG) or None
    connect = _split(",".join(getattr(args, "connect", None) or []))
    if mode != "router":  # the environment speaks for clients; a router connects only when told
        connect = connect or _split(env.get(ENV_CONNECT))
    listen = _split(",".join(getattr(args, "listen", None) or [])) or _split(env.get(ENV_LISTEN))
    if mode == "router":
        listen = listen or ([] if config_file else [DEFAULT_ROUTER])
    elif not connect and not config_file:
        connect = [DEFAULT_ROUTER]
    return BusConfig(mode=mode, connect=connect, listen=listen, config_file=config_file,
                     connect_timeout_ms=connect_timeout_ms,
                     mesh_interfaces=_split(",".join(getattr(args, "mesh_interface", None) or [])))
