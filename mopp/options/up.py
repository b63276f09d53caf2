"""``mopp up``'s command line, light to import (``mopp up --help`` loads neither Zenoh nor the supervisor)."""

from __future__ import annotations

import argparse
import os

from shared.config import add_bus_arguments
from shared.keys import ENV_NAMESPACE, PREFIX, namespace_argument

DESCRIPTION = "Start the router and the services as OS processes, supervise them until Ctrl-C."
# service -> the module ``python -m`` runs (mopp/supervisor.py starts them)
SERVICE_MODULES: dict[str, str] = {
    "router": "shared.router",
    "planner": "services.planner",
    "detector": "services.detector",
    "slam": "services.slam",
    "replay": "services.replay",
    "ros2cam": "services.ros2cam",
    "fleet": "services.fleet",
}
DEFAULT_SERVICES = ("router", "planner", "detector", "slam")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mopp up", description=DESCRIPTION)
    add_bus_arguments(parser)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)  # deprecated: --listen (the router's endpoint)
    parser.add_argument("--services", default=",".join(DEFAULT_SERVICES),
                        help=f"comma-separated, from {','.join(SERVICE_MODULES)} (default: %(default)s)")
    parser.add_argument("--no-restart", action="store_true", help="do not restart a service that dies")
    parser.add_argument("--log-dir", help="write each service's log to LOG_DIR/<service>.log")
    parser.add_argument("--timeout", type=float, default=90.0, help="seconds to wait for liveliness")
    parser.add_argument("--state-dir", help="services persist their state here and recover it on restart")
    parser.add_argument("--namespace", type=namespace_argument, default=os.environ.get(ENV_NAMESPACE, PREFIX),
                        help="key prefix of this stack, passed to every service (a vehicle or fleet name; default "
                             f"%(default)s; env {ENV_NAMESPACE}): two stacks with two namespaces share one router")
    parser.add_argument("--replica", action="store_true",
                        help="the planner is a replica: it starts beside the planner another host runs in this "
                             "namespace, and both answer plans (docs/mesh.md)")
    replay = parser.add_argument_group("replay (with --services ...,replay)")
    replay.add_argument("--source", metavar="PATH", help="the camera source the replay publishes (KITTI sequence "
                        "folder, EuRoC folder or ROS 2 bag; docs/sources.md)")
    replay.add_argument("--kitti", metavar="ROOT", help="the dataset the replay publishes (ROOT/sequences/NN)")
    replay.add_argument("--sequence", help="its sequence number (default 00)")
    replay.add_argument("--rate", help="1 = real time (default), 0 = as fast as possible")
    camera = parser.add_argument_group("live ROS 2 camera (with --services ...,ros2cam; docs/sources.md)")
    camera.add_argument("--left-topic", help="its left image topic (default /stereo/left/image_raw)")
    camera.add_argument("--right-topic", help="its right image topic (default /stereo/right/image_raw)")
    camera.add_argument("--compressed", action="store_true", help="the image topics are CompressedImage")
    return parser
