"""The mesh's configuration (routers, vehicle-only keys) in real Zenoh configs, the netns helper's clean-up,
and the one line a bad vehicle name gets at every entry point a fleet uses."""

from __future__ import annotations

import json
import subprocess

import pytest
import zenoh

from mopp.mesh import Mesh, remove_stale_meshes, why_no_netns
from shared.config import BusConfig, bus_config_from_args
from shared.keys import VEHICLE_ONLY_PATTERNS, KeySpace
from shared.mesh_policy import mesh_access_control


def test_a_mesh_router_links_only_to_the_given_routers_and_keeps_camera_keys_off_the_mesh():
    conf = BusConfig(mode="router", connect=["tcp/10.0.0.2:7447"], listen=["tcp/0.0.0.0:7447"],
                     mesh_interfaces=["eth0"]).to_zenoh()
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.2:7447"]
    assert conf.get_json("scouting/gossip/enabled") == "false"
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/shared_memory/enabled") == "false"  # all of it goes over the links
    # a vanished far router holds nothing for long: a blocked mesh link is closed after 200 ms, not Zenoh's 5 s
    assert conf.get_json("transport/link/tx/queue/congestion_control/block/wait_before_close") == "200000"
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "allow"
    assert acl["subjects"][0]["interfaces"] == ["eth0"]
    assert acl["rules"][0]["permission"] == "deny" and acl["rules"][0]["key_exprs"] == list(VEHICLE_ONLY_PATTERNS)
    assert {"put", "reply", "declare_subscriber"} <= set(acl["rules"][0]["messages"])


def test_camera_keys_of_every_namespace_are_vehicle_only_and_nothing_else_is():
    pattern = zenoh.KeyExpr(VEHICLE_ONLY_PATTERNS[0])
    for keys in (KeySpace("mopp/car1"), KeySpace("fleet/north/car2")):
        for key in (keys.camera_stereo, keys.camera_calibration, keys.camera_gnss, keys.camera_imu):
            assert pattern.intersects(zenoh.KeyExpr(key)), key
        for key in (keys.slam_keyframe, keys.slam_loop, keys.slam_poses, keys.detector_edge(1, 2), keys.plan,
                    keys.graph, keys.alive("slam"), keys.stats("planner")):
            assert not pattern.intersects(zenoh.KeyExpr(key)), key


def test_a_plain_router_or_client_gets_no_mesh_rules():
    assert BusConfig(mode="router", listen=["tcp/127.0.0.1:7447"]).to_zenoh().get_json(
        "access_control/enabled") == "false"
    client = BusConfig(connect=["tcp/127.0.0.1:7447"]).to_zenoh()
    assert client.get_json("access_control/enabled") == "false"


def test_mesh_interfaces_come_from_the_router_flag():
    import argparse

    args = argparse.Namespace(connect=["tcp/10.0.0.2:7447"], listen=None, zenoh_config=None,
                              mesh_interface=["eth0,wlan0"])
    assert bus_config_from_args(args, mode="router").mesh_interfaces == ["eth0", "wlan0"]
    with pytest.raises(ValueError, match="network interface name"):
        mesh_access_control([""])


@pytest.mark.parametrize("main, argv", [
    ("shared.router", ["--namespace", "mopp/car 1"]),
    ("shared.router", ["--mesh-interface", "an-interface-name-too-long"]),
    ("services.planner", ["--namespace", "mopp/car*", "--replica"]),
    ("mopp.mesh_probe", ["feed", "mopp/$*"]),
    ("mopp.mesh_probe", ["ask", "mopp//car1", "1"]),
    ("services.fleet", ["--vehicles", "car1,car 2"]),
])
def test_a_bad_vehicle_name_or_interface_gets_one_line(main, argv, capsys):
    module = __import__(main, fromlist=["main"])
    with pytest.raises(SystemExit) as exit_:
        module.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len([line for line in err if "error:" in line]) == 1 and "Traceback" not in "\n".join(err), err
    assert "not a valid key" in err[-1] or "network interface" in err[-1], err


@pytest.mark.parametrize("argv", [["up", "--namespace", "car/", "--services", "planner"],
                                  ["plan", "--namespace", "mopp/c ar", "--start", "0", "--goal", "1"],
                                  ["status", "--namespace", "mopp/*"]])
def test_mopp_commands_refuse_a_bad_vehicle_name_in_one_line(argv, capsys):
    from mopp.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "not a valid key prefix" in err.strip().splitlines()[-1] and "Traceback" not in err, err


def test_the_netns_mesh_cleans_up_even_when_the_work_fails():
    if reason := why_no_netns():
        pytest.skip(f"no network namespaces here: {reason}")
    with pytest.raises(RuntimeError, match="boom"), Mesh(2) as mesh:
        names = [h.netns for h in mesh.hosts] + [mesh.switch]
        sleeper = mesh.popen(0, ["sleep", "60"])
        assert mesh.hosts[0].address in mesh.run(0, ["ip", "-4", "addr", "show", "eth0"]).stdout
        raise RuntimeError("boom")
    assert sleeper.wait(5) == -9
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not [n for n in names if n in listed.split()], listed


def test_a_mesh_left_by_a_process_killed_with_9_is_removed_by_the_next():
    if reason := why_no_netns():
        pytest.skip(f"no network namespaces here: {reason}")
    dead = subprocess.Popen(["true"])
    dead.wait()  # a pid that no longer runs
    stale = f"mopp{dead.pid}-h0"
    subprocess.run(["ip", "netns", "add", stale], check=True)
    try:
        assert stale in remove_stale_meshes()
        assert stale not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    finally:
        subprocess.run(["ip", "netns", "del", stale], capture_output=True)
