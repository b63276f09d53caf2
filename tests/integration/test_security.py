"""Zenoh security of a MOPP deployment, for real: TLS, user/password authentication, access control.

The secrets come from compose/make-secrets.sh (certificates made with openssl, random passwords) and
the configurations are those of compose/zenoh/, with only the container paths and the port changed. A
real router (``python -m shared.router --zenoh-config``) and a real planner run under the product's
Supervisor; every check opens real Zenoh sessions over TLS.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from mopp.supervisor import Supervisor
from shared import keys
from shared.messages import EdgeCounts, KeyframeEvent, decode
from tests.conftest import free_port, require_shared

pytestmark = pytest.mark.integration

REPO_ROOT = Path(__file__).resolve().parents[2]
CONTAINER_DIR = "/etc/mopp/zenoh"  # where the compose files expect the secrets
IDENTITY = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0]


@dataclass
class Deployment:
    """Secrets and endpoint of the running router; :meth:`session` opens a client as one user."""

    secrets: Path
    endpoint: str
    passwords: dict[str, str]
    supervisor: Supervisor

    def client_config(self, user: str | None, password: str | None = None, *, template: str = "client-viewer.json5",
                      endpoint: str | None = None, with_ca: bool = True, timeout_ms: int = 3000) -> zenoh.Config:
        conf = zenoh.Config.from_file(str(self.secrets / template))
        conf.insert_json5("connect/endpoints", json.dumps([endpoint or self.endpoint]))
        conf.insert_json5("connect/timeout_ms", str(timeout_ms))  # a refused client fails after this
        if not with_ca:
            conf.insert_json5("transport/link/tls/root_ca_certificate", "null")
        if password is None and user is not None:
            password = self.passwords[user]
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password if user is not None else None))
        return conf

    def session(self, user: str, password: str | None = None) -> zenoh.Session:
        return zenoh.open(self.client_config(user, password))


def make_secrets(tmp: Path) -> Path:
    """Run compose/make-secrets.sh on a copy of compose/ and point the files at the copy."""
    copy = tmp / "compose"
    shutil.copytree(REPO_ROOT / "compose", copy, ignore=shutil.ignore_patterns("secrets"))
    subprocess.run(["sh", str(copy / "make-secrets.sh"), "localhost", "127.0.0.1"], check=True,
                   capture_output=True, timeout=120)
    secrets = copy / "secrets"
    for config in secrets.glob("*.json5"):
        config.write_text(config.read_text().replace(CONTAINER_DIR, str(secrets)))
    return secrets


def wait_for_alive(deployment: Deployment, service: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:  # on a loaded machine the TLS router may take longer than one 3 s connect attempt
            session = deployment.session("operator")
        except zenoh.ZError:
            time.sleep(0.5)
            continue
        with session:
            while time.monotonic() < deadline:
                replies = session.liveliness().get(keys.alive(service), timeout=1.0)
                if any(r.ok is not None for r in replies):
                    return
                time.sleep(0.2)
    raise RuntimeError(f"{service} not alive after {timeout} s")


def logs(log_dir: Path) -> str:
    return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-3000:]}" for f in sorted(log_dir.glob("*.log")))


@pytest.fixture(scope="module")
def deployment(tmp_path_factory) -> Iterator[Deployment]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (needed to make the TLS certificates)")
    tmp = tmp_path_factory.mktemp("security")
    secrets = make_secrets(tmp)
    passwords = dict(line.split(":", 1) for line in (secrets / "usrpwd.txt").read_text().splitlines())
    endpoint = f"tls/127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "MOPP_ZENOH"))}
    supervisor = Supervisor.for_services(
        ["router", "planner"], endpoint, logging.getLogger("test.security"),
        extra_args={"router": ["--zenoh-config", str(secrets / "router.json5")],
                    "planner": ["--zenoh-config", str(secrets / "client-planner.json5")]},
        env=env, restart=False, log_dir=str(tmp / "logs"))
    supervisor.start_all()
    deployed = Deployment(secrets, endpoint, passwords, supervisor)
    try:
        wait_for_alive(deployed, "planner")
    except RuntimeError as exc:
        supervisor.stop_all()
        raise RuntimeError(f"{exc}\n{logs(tmp / 'logs')}") from None
    yield deployed
    supervisor.stop_all()


def replies_of(session: zenoh.Session, selector: str, timeout: float = 5.0) -> list[tuple[bool, bytes]]:
    """(ok, payload) of every reply, unconsolidated, so that a second replier would show."""
    replies = session.get(selector, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)
    return [(True, r.ok.payload.to_bytes()) if r.ok is not None else (False, r.err.payload.to_bytes())
            for r in replies]


def planner_graph(session: zenoh.Session) -> dict:
    ((ok, payload),) = replies_of(session, keys.GRAPH)
    assert ok, payload
    return json.loads(payload)


def keyframe(kf_id: int, prev: int | None = None) -> bytes:
    pose = list(IDENTITY)
    pose[11] = 2.0 * kf_id  # 2 m apart along z
    return KeyframeEvent(kf_id, 10 * kf_id, float(kf_id), pose, prev, None if prev is None else 10 * prev,
                         0.0 if prev is None else 2.0).encode()


# --- authentication ---------------------------------------------------------------------------------


def refused(deployment: Deployment, user: str | None, password: str | None = None, **kwargs) -> bool:
    """True when opening a session as ``user`` fails (Zenoh retries until the connect timeout)."""
    try:
        session = zenoh.open(deployment.client_config(user, password, timeout_ms=1500, **kwargs))
    except zenoh.ZError:
        return True
    session.close()
    return False


def test_client_without_credentials_is_refused(deployment):
    assert refused(deployment, None)
    assert not refused(deployment, "viewer")  # the same configuration with the password is let in


def test_client_with_a_wrong_password_or_unknown_user_is_refused(deployment):
    assert refused(deployment, "viewer", "not-the-password")
    assert refused(deployment, "slam-user", deployment.passwords["viewer"])  # another user's password
    assert refused(deployment, "intruder", "x")


def test_client_that_cannot_verify_the_router_certificate_is_refused(deployment):
    # Without the deployment's CA the router's certificate is not trusted: no session, password unsent.
    assert refused(deployment, "viewer", with_ca=False)


def test_plain_tcp_is_not_served(deployment):
    tcp = deployment.endpoint.replace("tls/", "tcp/")
    assert refused(deployment, "viewer", endpoint=tcp)


# --- access control ---------------------------------------------------------------------------------


def test_authorised_users_can_query_plan_and_graph(deployment):
    for user in ("viewer", "planner-user"):
        with deployment.session(user) as session:
            replies = replies_of(session, f"{keys.PLAN}?start=987654;goal=1")
            # The real planner answered (one reply): this keyframe does not exist, and it says so.
            assert len(replies) == 1, (user, replies)
            ok, payload = replies[0]
            assert not ok and b"unknown start keyframe 987654" in payload, (user, payload)
            assert "nodes" in planner_graph(session)


def test_only_the_slam_user_publication_of_a_keyframe_is_delivered(deployment):
    with (deployment.session("detector-user") as reader, deployment.session("slam-user") as slam,
          deployment.session("planner-user") as planner_user, deployment.session("viewer") as viewer):
        received: list[int] = []
        reader.declare_subscriber(keys.SLAM_KEYFRAME,
                                  lambda s: received.append(decode(KeyframeEvent, s.payload.to_bytes()).id))
        publisher = slam.declare_publisher(keys.SLAM_KEYFRAME)
        deadline = time.monotonic() + 5
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        planner_user.put(keys.SLAM_KEYFRAME, keyframe(900))
        viewer.put(keys.SLAM_KEYFRAME, keyframe(901))
        time.sleep(1.0)  # the forbidden ones had all the time to arrive
        publisher.put(keyframe(0))
        publisher.put(keyframe(1, prev=0))
        deadline = time.monotonic() + 5
        while len(received) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert received == [0, 1]
        graph = planner_graph(viewer)
        assert {n["id"] for n in graph["nodes"]} == {0, 1}  # the planner saw slam's keyframes only


def test_only_the_detector_user_may_publish_counts(deployment):
    with (deployment.session("detector-user") as detector, deployment.session("viewer") as viewer,
          deployment.session("slam-user") as slam):
        slam.put(keys.SLAM_KEYFRAME, keyframe(0))
        slam.put(keys.SLAM_KEYFRAME, keyframe(1, prev=0))
        forged = EdgeCounts(0, 1, {"car": 99, "truck": 99}, "tracked", 5, 0, revision=50).encode()
        viewer.put(keys.detector_edge(0, 1), forged)
        slam.put(keys.detector_edge(0, 1), forged)  # slam may publish keyframes, not counts
        time.sleep(1.0)
        publisher = detector.declare_publisher(keys.detector_edge(0, 1))
        deadline = time.monotonic() + 5
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        publisher.put(EdgeCounts(0, 1, {"car": 3, "truck": 1}, "tracked", 5, 0, revision=1).encode())
        deadline = time.monotonic() + 5
        edge = None
        while time.monotonic() < deadline:
            edge = next(e for e in planner_graph(viewer)["edges"] if (e["a"], e["b"]) == (0, 1))
            if edge["counts_known"]:
                break
            time.sleep(0.1)
        assert edge is not None and edge["costs"]["car"] == 3 and edge["costs"]["truck"] == 1, edge


def test_every_user_hears_the_planners_announcements_and_none_can_forge_one(deployment):
    """mopp/planner/plans: the planner may put it, every user may subscribe; a viewer's forged one is dropped."""
    with deployment.session("viewer") as listener, deployment.session("viewer") as impostor, \
            deployment.session("viewer") as asker:
        heard: list[dict] = []
        listener.declare_subscriber(keys.PLANNER_PLANS, lambda s: heard.append(json.loads(s.payload.to_bytes())))
        time.sleep(0.5)
        impostor.put(keys.PLANNER_PLANS, b'{"request": {}, "plan": {"start": 0, "goal": 1, "paths": "fake"}}')
        time.sleep(0.5)
        ((ok, payload),) = replies_of(asker, f"{keys.PLAN}?start=0;goal=1")
        assert ok, payload
        deadline = time.monotonic() + 5
        while not heard and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
    assert heard == [{"request": {"start": "0", "goal": "1"}, "plan": json.loads(payload)}], heard


def test_viewer_cannot_serve_a_fake_plan_nor_read_the_counters(deployment):
    with deployment.session("viewer") as impostor, deployment.session("viewer") as viewer, \
            deployment.session("operator") as operator:
        impostor.declare_queryable(keys.PLAN, lambda q: q.reply(keys.PLAN, b'{"paths": "fake"}'))
        time.sleep(0.5)
        replies = replies_of(viewer, f"{keys.PLAN}?start=987654;goal=1")
        assert [ok for ok, _ in replies] == [False], replies  # only the real planner's refusal
        assert all(b"fake" not in payload for _, payload in replies)
        assert replies_of(viewer, keys.stats("planner"), timeout=2.0) == []
        ((ok, payload),) = replies_of(operator, keys.stats("planner"))
        assert ok and json.loads(payload)["service"] == "planner"


def test_a_service_user_cannot_impersonate_another_service(deployment):
    with deployment.session("viewer") as viewer, deployment.session("slam-user") as slam:
        token = slam.liveliness().declare_token(keys.alive("planner-impostor"))
        time.sleep(0.5)
        alive = sorted(str(r.ok.key_expr) for r in viewer.liveliness().get(keys.ALIVE_PATTERN, timeout=2.0)
                       if r.ok is not None)
        token.undeclare()
    assert keys.alive("planner") in alive and keys.alive("router") in alive
    assert keys.alive("planner-impostor") not in alive


def shared_data(*parts: str) -> Path:
    return require_shared(*parts)


def counters_of(session: zenoh.Session, service: str) -> dict:
    ((ok, payload),) = replies_of(session, keys.stats(service))
    assert ok, payload
    return json.loads(payload)["counters"]


@pytest.mark.slow
def test_the_whole_pipeline_runs_under_the_access_rules(deployment, tmp_path):
    """Replay, slam and detector with their own users: every flow the product needs is allowed."""
    kitti = shared_data("data", "kitti-mini")
    secrets = deployment.secrets
    extra = {name: ["--zenoh-config", str(secrets / f"client-{name}.json5")] for name in ("detector", "slam", "replay")}
    extra["replay"] += ["--kitti", str(kitti), "--sequence", "06", "--rate", "1", "--no-progress"]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "MOPP_ZENOH"))}
    services = Supervisor.for_services(["detector", "slam", "replay"], deployment.endpoint,
                                       logging.getLogger("test.security"), extra_args=extra, env=env,
                                       restart=False, log_dir=str(tmp_path / "logs"))
    with deployment.session("operator") as operator:
        before = counters_of(operator, "planner")
        services.start_all()
        try:
            replay = next(c for c in services.children if c.name == "replay")
            assert replay.process.wait(timeout=240) == 0, logs(tmp_path / "logs")
            deadline = time.monotonic() + 30
            while True:  # slam's last keyframes and the detector's last edges follow the end of the sequence
                slam, detector = counters_of(operator, "slam"), counters_of(operator, "detector")
                planner = counters_of(operator, "planner")
                got = {name: planner.get(f"received:{name}", 0) - before.get(f"received:{name}", 0)
                       for name in ("keyframe", "edge_counts", "poses")}
                wanted = {"keyframe": slam.get("keyframes", 0), "edge_counts": detector.get("edges_published", 0),
                          "poses": slam.get("optimisations", 0)}
                if (got == wanted and slam.get("sequences_finished")) or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
        finally:
            services.stop_all()
    assert slam["received:calibration"] == 1 and slam["frames_tracked"] > 0, slam
    assert detector["frames_processed"] > 0 and detector["received:keyframe"] == slam["keyframes"], detector
    assert wanted["keyframe"] > 0 and wanted["edge_counts"] > 0 and got == wanted, (got, wanted)
    assert not any(c.get("rejected") for c in (slam, detector, planner)), (slam, detector, planner)


def test_the_planner_is_still_serving(deployment):
    planner = next(c for c in deployment.supervisor.children if c.name == "planner")
    assert planner.running()
    assert sys.executable in planner.argv
