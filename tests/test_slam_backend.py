"""SLAM back end: real gtsam optimisation on synthetic drives, robust loops, the child-process wrapper.

The synthetic drives (landmarks, drifting front end) come from ``tests/test_loop_closing.py``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from services.slam.backend import (
    BackendConfig,
    BackendCore,
    BackendError,
    BackendProcess,
    BackendProcessError,
    LoopAccepted,
    PosesOptimised,
)
from services.slam.keyframes import Keyframe
from services.slam.loop_closing import KeyframeFormatError
from services.slam.pose_graph import (
    DuplicateKeyframeError,
    InvalidPoseError,
    PoseGraph,
    PoseGraphConfig,
    UnknownKeyframeError,
)
from tests.test_loop_closing import CAMERA, drift_poses, drive, revisit_drive, square_lap

REPO_ROOT = Path(__file__).resolve().parents[1]


def ate(poses: dict[int, np.ndarray] | np.ndarray, gt: np.ndarray) -> float:
    """RMS camera-centre error (m), not aligned: both trajectories start at the identity."""
    est = np.array([poses[k][:3, 3] for k in range(len(gt))])
    return float(np.sqrt(np.mean(np.sum((est - gt[:, :3, 3]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def drive_with_revisit():
    # a lap and half a lap again, a heading bias of 0.03 deg per keyframe: ~3 m ATE to remove
    return revisit_drive(seed=3, overlap_m=150.0, yaw_bias=5e-4)


@pytest.fixture(scope="module")
def core_run(drive_with_revisit):
    core = BackendCore(CAMERA)
    events = [e for kf in drive_with_revisit.keyframes for e in core.add_keyframe(kf)]
    return core, events, core.final_poses()


# ---- BackendCore ------------------------------------------------------------------------------------

def test_core_accepts_loops_and_optimisation_reduces_ate(drive_with_revisit, core_run):
    d = drive_with_revisit
    core, events, final = core_run
    loops = [e for e in events if isinstance(e, LoopAccepted)]
    assert len(loops) >= 10
    for loop in loops:  # every accepted loop is a real revisit (ground truth within 10 m)
        assert np.linalg.norm(d.gt[loop.a][:3, 3] - d.gt[loop.b][:3, 3]) < 10.0
    before, after = ate(d.frontend, d.gt), ate(final, d.gt)
    assert before > 2.0
    assert after < 0.4 * before, (before, after)
    assert set(final) == {kf.id for kf in d.keyframes}


def test_core_events_come_in_pairs_with_growing_versions(core_run):
    core, events, _ = core_run
    assert events, "no events at all"
    for loop, optimised in zip(events[::2], events[1::2], strict=True):
        assert isinstance(loop, LoopAccepted) and isinstance(optimised, PosesOptimised)
        assert loop.b in optimised.poses
    versions = [e.version for e in events if isinstance(e, PosesOptimised)]
    assert versions == list(range(1, len(versions) + 1))
    assert core.version == versions[-1] + 1  # final_poses() optimised once more


def test_core_rejects_bad_keyframes_without_changing_state(drive_with_revisit):
    kfs = drive_with_revisit.keyframes
    core = BackendCore(CAMERA)
    core.add_keyframe(kfs[0])
    with pytest.raises(KeyframeFormatError, match="already added"):
        core.add_keyframe(kfs[0])
    orphan = Keyframe(**{**kfs[1].__dict__, "prev_id": 77})
    with pytest.raises(UnknownKeyframeError, match="prev_id 77"):
        core.add_keyframe(orphan)
    core.add_keyframe(kfs[1])  # still accepts the right one afterwards
    assert len(core.pose_graph) == 2 and len(core.detector) == 2


# ---- PoseGraph directly -------------------------------------------------------------------------------

def square_graph(config: PoseGraphConfig, wrong_loop: bool) -> tuple[PoseGraph, np.ndarray]:
    """Two square laps, drifting odometry, a true loop every 10 keyframes of lap 2, optionally a wrong one."""
    gt = drive(square_lap() * 2)
    lap = len(drive(square_lap())) - 1
    fe, dist = drift_poses(gt, np.random.default_rng(4), yaw_bias=4e-4)
    graph = PoseGraph(config)
    for k in range(len(gt)):
        graph.add_keyframe(k, fe[k], k - 1 if k else None, dist[k] if k else None)
    for b in range(lap, len(gt), 10):
        graph.add_loop(b - lap, b, np.linalg.inv(gt[b - lap]) @ gt[b])
    if wrong_loop:
        # claims keyframe lap+80 sits where keyframe 10 is: they are on different sides of the square
        graph.add_loop(10, lap + 80, np.eye(4))
    return graph, gt


def test_robust_kernel_limits_the_damage_of_a_wrong_loop():
    results = {}
    for kernel in ("none", "huber", "cauchy"):
        for wrong in (False, True):
            graph, gt = square_graph(PoseGraphConfig(robust_kernel=kernel), wrong)
            results[kernel, wrong] = ate(graph.optimise(), gt)
    clean = results["huber", False]
    assert results["none", True] > 10 * clean  # a Gaussian wrong loop wrecks the map
    for kernel in ("huber", "cauchy"):
        assert results[kernel, True] < 0.1 * results["none", True], results
        assert results[kernel, True] < clean + 1.0, results


@pytest.mark.parametrize(("kernel", "closes"), [("huber", True), ("cauchy", False)])
def test_why_huber_is_the_default_a_far_true_loop_must_close(kernel, closes):
    """A heading drift of 0.11 deg per keyframe puts the first true loop 20+ sigmas off: Huber (convex)
    pulls lap 1 in; Cauchy (not convex) gives that loop almost no weight and the map stays bent."""
    gt = drive(square_lap())
    lap = len(gt) - 1
    fe, dist = drift_poses(gt, np.random.default_rng(4), yaw_bias=2e-3)
    graph = PoseGraph(PoseGraphConfig(robust_kernel=kernel))
    for k in range(len(gt)):
        graph.add_keyframe(k, fe[k], k - 1 if k else None, dist[k] if k else None)
    graph.add_loop(0, lap, np.linalg.inv(gt[0]) @ gt[lap])
    before, after = ate(fe, gt), ate(graph.optimise(), gt)
    assert before > 5.0
    assert (after < 0.5 * before) is closes, (kernel, before, after)


def test_isam2_and_levenberg_marquardt_agree():
    isam_graph, gt = square_graph(PoseGraphConfig(method="isam2"), wrong_loop=False)
    lm_graph, _ = square_graph(PoseGraphConfig(method="lm"), wrong_loop=False)
    before = ate(isam_graph.poses(), gt)
    isam, lm = isam_graph.optimise(), lm_graph.optimise()
    assert ate(isam, gt) < 0.5 * before
    worst = max(np.linalg.norm(isam[k][:3, 3] - lm[k][:3, 3]) for k in isam)
    assert worst < 0.05, worst


def test_new_keyframes_follow_earlier_corrections():
    """After a loop, a keyframe added by odometry starts from the corrected pose of its predecessor."""
    graph, _ = square_graph(PoseGraphConfig(), wrong_loop=False)
    poses = graph.optimise()
    last = max(poses)
    step = np.eye(4)
    step[2, 3] = 2.0
    graph.add_keyframe(last + 1, graph.frontend_poses()[last] @ step, last, 2.0)
    np.testing.assert_allclose(graph.estimate(last + 1), poses[last] @ step, atol=1e-9)


def test_pose_graph_rejects_bad_input():
    graph = PoseGraph()
    with pytest.raises(InvalidPoseError, match="4x4"):
        graph.add_keyframe(0, np.eye(3))
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    with pytest.raises(InvalidPoseError, match="rotation"):
        graph.add_keyframe(0, bad)
    graph.add_keyframe(0, np.eye(4))
    with pytest.raises(DuplicateKeyframeError):
        graph.add_keyframe(0, np.eye(4))
    with pytest.raises(UnknownKeyframeError, match="prev_id 5"):
        graph.add_keyframe(1, np.eye(4), prev_id=5)
    with pytest.raises(UnknownKeyframeError, match="keyframe 9"):
        graph.add_loop(0, 9, np.eye(4))
    with pytest.raises(ValueError, match="robust_kernel"):
        PoseGraphConfig(robust_kernel="tukey-ish")


def test_keyframe_without_predecessor_is_held_by_a_loose_prior():
    """A front-end restart (prev_id None) must not make the graph singular."""
    graph = PoseGraph()
    graph.add_keyframe(0, np.eye(4))
    far = np.eye(4)
    far[2, 3] = 50.0
    graph.add_keyframe(1, far)  # no prev_id
    step = far.copy()
    step[2, 3] = 52.0
    graph.add_keyframe(2, step, prev_id=1)
    poses = graph.optimise()
    assert poses[2][2, 3] == pytest.approx(52.0, abs=1e-6)


# ---- BackendProcess -------------------------------------------------------------------------------------

def test_backend_process_round_trip_matches_the_core(drive_with_revisit, core_run):
    kfs = drive_with_revisit.keyframes
    process = BackendProcess(CAMERA)
    process.start()
    try:
        assert process.is_alive() and process.pid != os.getpid()
        events = []
        for kf in kfs:
            process.submit(kf)
            events += process.poll()
        final = process.close(timeout=60.0)
    finally:
        if process.is_alive():
            process.close(timeout=10.0)
    events += process.poll()
    assert not process.is_alive()
    assert not [e for e in events if isinstance(e, BackendError)]
    _, core_events, core_final = core_run
    loops = [(e.a, e.b) for e in events if isinstance(e, LoopAccepted)]
    assert loops == [(e.a, e.b) for e in core_events if isinstance(e, LoopAccepted)]
    assert sum(isinstance(e, PosesOptimised) for e in events) == len(loops)
    assert set(final) == set(core_final)
    np.testing.assert_allclose(final[len(kfs) - 1], core_final[len(kfs) - 1], atol=1e-6)
    with pytest.raises(BackendProcessError, match="closed"):
        process.submit(kfs[0])


def test_backend_process_reports_child_errors_and_keeps_running(drive_with_revisit):
    kfs = drive_with_revisit.keyframes
    with BackendProcess(CAMERA, BackendConfig()) as process:
        process.submit(kfs[0])
        process.submit(Keyframe(**{**kfs[1].__dict__, "prev_id": 99}))  # valid arrays, unknown prev
        process.submit(kfs[1])
        with pytest.raises(KeyframeFormatError):  # malformed arrays are refused in the parent
            process.submit(Keyframe(**{**kfs[2].__dict__, "keypoints": np.zeros((3, 3))}))
        final = process.close(timeout=30.0)  # the child answers in order: every keyframe was handled
        errors = [e for e in process.poll() if isinstance(e, BackendError)]
    assert [(e.keyframe_id, e.error_type) for e in errors] == [(1, "UnknownKeyframeError")]
    assert "prev_id 99" in errors[0].message and "Traceback" in errors[0].traceback
    assert set(final) == {0, 1}
    assert not process.is_alive()


def _state(pid: int) -> str | None:
    """Process state letter from /proc, None when the pid is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_backend_child_exits_when_its_parent_is_killed():
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO_ROOT)!r})
        from services.slam.backend import BackendProcess
        from shared.camera import StereoCamera
        p = BackendProcess(StereoCamera(700.0, 700.0, 600.0, 180.0, 0.54, 1241, 376))
        p.start()
        print(p.pid, flush=True)
        time.sleep(120)
    """)
    # stderr is captured: the killed parent's resource tracker warns about its queues' semaphores
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        line = parent.stdout.readline()
        assert line.strip().isdigit(), f"the helper did not start a back end: {parent.stderr.read()}"
        child = int(line)
        assert _state(child) not in (None, "Z")
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 15
        while _state(child) not in (None, "Z") and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _state(child) in (None, "Z"), "the back-end child outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.communicate(timeout=10)


def test_core_refuses_a_thumbnail_of_another_size_before_touching_the_graph(drive_with_revisit):
    kfs = drive_with_revisit.keyframes
    core = BackendCore(CAMERA)
    core.add_keyframe(kfs[0])
    with pytest.raises(KeyframeFormatError, match="thumbnail has 9 pixels"):
        core.add_keyframe(Keyframe(**{**kfs[1].__dict__, "thumbnail": np.ones((3, 3))}))
    assert len(core.pose_graph) == 1 and len(core.detector) == 1
