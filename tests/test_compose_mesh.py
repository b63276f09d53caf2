"""compose/mesh/: one vehicle per host, its router meshed with the others', checked by the real Compose binary."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from shared.config import MESH_BLOCK_WAIT_US
from shared.mesh_policy import mesh_access_control
from tests.test_compose import COMPOSE_DIR, compose_binary

MESH_FILE = COMPOSE_DIR / "mesh" / "docker-compose.yml"
VEHICLE = {"MOPP_VEHICLE": "car2", "MOPP_MESH_PEERS": "tcp/10.0.0.1:7447,tcp/10.0.0.3:7447",
           "MOPP_MESH_IFACE": "enp3s0"}


def config(env: dict[str, str], *profiles: str, file: Path = MESH_FILE) -> subprocess.CompletedProcess:
    flags = [arg for profile in profiles for arg in ("--profile", profile)]
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MOPP_")}
    return subprocess.run([str(compose_binary()), "-f", str(file), *flags, "config", "--format", "json"],
                          capture_output=True, text=True, timeout=60, env={**clean, **env})


def test_a_vehicle_host_runs_its_router_meshed_and_its_services_in_its_namespace():
    result = config(VEHICLE, "replay", "planner")
    assert result.returncode == 0, result.stderr
    services = json.loads(result.stdout)["services"]
    assert set(services) == {"router", "slam", "detector", "replay", "planner"}
    router = services["router"]["command"]
    assert router[:3] == ["router", "--listen", "tcp/0.0.0.0:7447"]
    assert router[router.index("--connect") + 1] == VEHICLE["MOPP_MESH_PEERS"]
    assert router[router.index("--mesh-interface") + 1] == "enp3s0"
    assert router[router.index("--namespace") + 1] == "mopp/car2,mopp/fleet"
    for name, service in services.items():
        assert service["network_mode"] == "host", name  # the router sees the host's interfaces
        assert service["environment"]["MOPP_NAMESPACE"] == "mopp/car2", name
        assert service["environment"]["MOPP_ZENOH_CONNECT"] == "tcp/127.0.0.1:7447", name  # never via the mesh
    assert services["planner"]["command"] == ["planner", "--namespace", "mopp/fleet", "--replica"]


def test_a_vehicle_host_without_a_vehicle_name_is_refused():
    result = config({k: v for k, v in VEHICLE.items() if k != "MOPP_VEHICLE"})
    assert result.returncode != 0
    assert "MOPP_VEHICLE" in result.stderr


def test_the_mesh_router_configuration_file_holds_the_same_rules_as_the_flag():
    path = COMPOSE_DIR / "mesh" / "router.json5"
    conf = zenoh.Config.from_file(str(path))
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/shared_memory/enabled") == "false"
    assert conf.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close") == str(
        MESH_BLOCK_WAIT_US)
    acl = json.loads(conf.get_json("access_control"))
    expected = mesh_access_control(["eth0"])
    assert acl["enabled"] and acl["default_permission"] == expected["default_permission"]
    rule = {k: v for k, v in acl["rules"][0].items() if v is not None}
    assert rule == expected["rules"][0]
    assert acl["subjects"][0]["interfaces"] == ["eth0"]


def test_the_mesh_script_makes_hosts_with_routers_and_removes_them_on_ctrl_c():
    from mopp.mesh import why_no_netns

    if reason := why_no_netns():
        pytest.skip(f"no network namespaces here: {reason}")
    env = {**os.environ, "MOPP_MESH_TAG": f"mopp-t{os.getpid()}", "PATH": f"{Path(sys.executable).parent}:"
           f"{os.environ['PATH']}", "PYTHONPATH": str(COMPOSE_DIR.parent)}
    up = subprocess.Popen(["sh", str(COMPOSE_DIR / "mesh.sh"), "up", "2"], env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    try:
        output = [up.stdout.readline() for _ in range(3)]
        assert output[-1].startswith("Ctrl-C removes the mesh"), output
        listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert f"mopp-t{os.getpid()}-h1" in listed
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(20)
    assert up.returncode == 0
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"mopp-t{os.getpid()}-" not in listed


def test_the_mesh_script_explains_itself():
    result = subprocess.run(["sh", str(COMPOSE_DIR / "mesh.sh")], capture_output=True, text=True, timeout=10)
    assert result.returncode == 2 and "compose/mesh.sh up 2" in result.stdout
