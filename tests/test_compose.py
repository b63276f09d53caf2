"""The docker compose deployment (compose/): validated by the real Docker Compose binary.

No container engine runs here, so ``docker-compose config -q`` (the binary shipped by the PyPI package
compose-go) is the check: it parses the file, resolves anchors and variables and validates every field
against the Compose specification, exiting 1 on any error. Its Python wrapper always exits 0, so the
binary itself is called. The Zenoh configurations and the secrets script are checked for real too.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

REPO_ROOT = Path(__file__).resolve().parents[1]
COMPOSE_DIR = REPO_ROOT / "compose"
COMPOSE_FILE = COMPOSE_DIR / "docker-compose.yml"
SERVICES = {"router", "planner", "detector", "slam", "replay"}
USERS = {"slam-user", "detector-user", "planner-user", "replay-user", "operator", "viewer"}


def compose_binary() -> Path:
    """The docker-compose binary inside the compose-go package, or skip when it is not installed."""
    spec = importlib.util.find_spec("compose")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("compose-go is not installed (pip install compose-go)")
    binary = Path(next(iter(spec.submodule_search_locations))) / "docker-compose"
    if not binary.is_file():
        pytest.skip(f"compose-go installed without its binary at {binary}")
    return binary


def compose(*args: str, file: Path = COMPOSE_FILE) -> subprocess.CompletedProcess:
    return subprocess.run([str(compose_binary()), "-f", str(file), *args], capture_output=True, text=True,
                          timeout=60)


def test_compose_file_is_valid():
    result = compose("--profile", "replay", "config", "-q")
    assert result.returncode == 0, result.stderr


def test_compose_lists_every_service_with_replay_as_a_profile():
    default = compose("config", "--services")
    with_replay = compose("--profile", "replay", "config", "--services")
    assert default.returncode == 0 and with_replay.returncode == 0, default.stderr + with_replay.stderr
    assert set(default.stdout.split()) == SERVICES - {"replay"}
    assert set(with_replay.stdout.split()) == SERVICES


def test_compose_wires_security_state_and_dataset():
    result = compose("--profile", "replay", "config", "--format", "json")
    assert result.returncode == 0, result.stderr
    services = json.loads(result.stdout)["services"]
    assert services["router"]["command"][-1] == "/etc/mopp/zenoh/router.json5"
    for name in ("planner", "detector", "slam", "replay"):
        env = services[name]["environment"]
        assert env["MOPP_ZENOH_CONNECT"] == "tls/router:7447", name
        assert env["ZENOH_CONFIG"] == f"/etc/mopp/zenoh/client-{name}.json5", name
        mounts = {v["target"]: v for v in services[name]["volumes"]}
        assert mounts["/etc/mopp/zenoh"]["read_only"], name
    for name in ("planner", "detector", "slam"):
        assert any(v["target"] == "/var/lib/mopp" and v["type"] == "volume" for v in services[name]["volumes"])
    data = next(v for v in services["replay"]["volumes"] if v["target"] == "/data")
    assert data["read_only"]


@pytest.mark.parametrize("broken, expected", [
    (("condition: service_started", "condition: service_sleepy"), "condition"),
    (("  planner:\n", "  planner:\n    restart_policy_bogus: 3\n"), "restart_policy_bogus"),
    (('"${MOPP_ROUTER_PORT:-7447}:7447"', '"99999999:7447"'), "hostPort"),
    (("<<: *mopp\n", "<<: *nope\n"), "anchor"),
])
def test_a_broken_copy_fails_validation(tmp_path, broken, expected):
    old, new = broken
    text = COMPOSE_FILE.read_text()
    assert old in text, f"the test's edit no longer applies: {old!r}"
    copy = tmp_path / "docker-compose.yml"
    copy.write_text(text.replace(old, new, 1))
    result = compose("config", "-q", file=copy)
    assert result.returncode != 0
    assert expected in result.stderr


@pytest.mark.parametrize("path", sorted((COMPOSE_DIR / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_configurations_parse(path):
    conf = zenoh.Config.from_file(str(path))  # raises on unknown keys and wrong types
    if path.name == "router.json5":
        assert conf.get_json("mode") == '"router"'
        assert conf.get_json("access_control/enabled") == "true"
        assert conf.get_json("access_control/default_permission") == '"deny"'
        assert all(e.startswith("tls/") for e in json.loads(conf.get_json("listen/endpoints")))
    else:
        assert conf.get_json("mode") == '"client"'
        assert conf.get_json("transport/auth/usrpwd/user").strip('"') in USERS


def test_make_secrets_writes_certificates_passwords_and_configs(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    copy = tmp_path / "compose"
    shutil.copytree(COMPOSE_DIR, copy, ignore=shutil.ignore_patterns("secrets"))
    result = subprocess.run(["sh", str(copy / "make-secrets.sh"), "router", "127.0.0.1"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    secrets = copy / "secrets"
    pairs = dict(line.split(":", 1) for line in (secrets / "usrpwd.txt").read_text().splitlines())
    assert set(pairs) == USERS
    assert all(len(p) == 48 and "CHANGE-ME" not in p for p in pairs.values())
    for client in secrets.glob("client-*.json5"):
        conf = zenoh.Config.from_file(str(client))
        user = conf.get_json("transport/auth/usrpwd/user").strip('"')
        assert conf.get_json("transport/auth/usrpwd/password").strip('"') == pairs[user]
    zenoh.Config.from_file(str(secrets / "router.json5"))
    text = subprocess.run(["openssl", "x509", "-in", str(secrets / "router.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "DNS:router" in text and "IP Address:127.0.0.1" in text
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(secrets / "ca.pem"), str(secrets / "router.pem")],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_web_page_runs_as_the_viewer_on_the_hosts_loopback():
    result = compose("--profile", "web", "config", "--format", "json")
    assert result.returncode == 0, result.stderr
    web = json.loads(result.stdout)["services"]["web"]
    assert web["command"][0] == "web"
    assert web["environment"]["ZENOH_CONFIG"] == "/etc/mopp/zenoh/client-viewer.json5"
    assert [(p["host_ip"], p["target"]) for p in web["ports"]] == [("127.0.0.1", 8321)]
