"""The synthetic town: KITTI layout, determinism, stereo geometry, ground-truth boxes, cache, routes.

Most tests render the short route (a smaller town, so quicker to generate); the default route's own
properties are checked on its poses only.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mopp.synth import render
from mopp.synth.cli import main as synth_main
from mopp.synth.render import KITTI_CAMERA, Renderer, right_pose
from mopp.synth.route import (
    RouteError,
    builtin_route,
    long_route,
    named_route,
    route_from_kitti_poses,
    short_route,
)
from mopp.synth.town import generate_town
from mopp.synth.writer import SynthError, SynthParams, manifest_for, render_sequence
from shared.kitti import KittiSequence
from tests.conftest import require_shared

REPO_ROOT = Path(__file__).resolve().parents[1]
FRAMES = 12


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    result = render_sequence(out, SynthParams(frames=FRAMES, route="short"), workers=1, progress=False)
    assert not result.reused and result.frames == FRAMES
    return out


@pytest.fixture(scope="module")
def town_and_route():
    route = short_route()
    return generate_town(route, seed=0, density=0.9, truck_share=0.25), route


def test_layout_is_complete_kitti(rendered: Path) -> None:
    seq = rendered / "sequences" / "00"
    for sub in ("image_0", "image_1"):
        names = sorted(p.name for p in (seq / sub).glob("*.png"))
        assert names == [f"{i:06d}.png" for i in range(FRAMES)]
        for name in names[:3]:
            assert cv2.imread(str(seq / sub / name), cv2.IMREAD_UNCHANGED).shape == (376, 1241)
    times = np.loadtxt(seq / "times.txt")
    assert np.allclose(times, np.arange(FRAMES) * 0.1)
    calib = {
        line.split(":")[0]: np.array(line.split()[1:], float).reshape(3, 4)
        for line in (seq / "calib.txt").read_text().splitlines()
    }
    assert set(calib) == {"P0", "P1", "P2", "P3"}
    fx = calib["P0"][0, 0]
    assert 700 < fx < 730 and 600 < calib["P0"][0, 2] < 615 and 180 < calib["P0"][1, 2] < 190
    assert calib["P1"][0, 3] == pytest.approx(-fx * 0.5371, rel=1e-9)
    poses = np.loadtxt(rendered / "poses" / "00.txt").reshape(-1, 3, 4)
    assert len(poses) == FRAMES
    assert np.allclose(poses[0], np.eye(4)[:3])
    # Camera frames are rotations; the car moves forward (+z first) at a KITTI-like speed.
    for p in poses:
        assert np.allclose(p[:, :3] @ p[:, :3].T, np.eye(3), atol=1e-9)
    speed = np.linalg.norm(np.diff(poses[:, :, 3], axis=0), axis=1) / 0.1
    assert poses[1, 2, 3] > 0 and np.all((speed > 4) & (speed < 13))
    manifest = json.loads((seq / "manifest.json").read_text())
    assert manifest["params"]["seed"] == 0 and manifest["frames"] == FRAMES and manifest["version"]
    assert manifest["params"]["route"] == "short"


def test_layout_reads_with_the_project_kitti_reader(rendered: Path) -> None:
    seq = KittiSequence.open(rendered, "00")
    assert len(seq) == FRAMES
    assert seq.calibration.baseline == pytest.approx(0.5371)
    left, right = seq.read(0)
    assert left.shape == right.shape == (376, 1241)
    assert seq.ground_truth is not None and len(seq.ground_truth) == FRAMES


def test_same_seed_same_bytes_with_two_workers(rendered: Path, tmp_path: Path) -> None:
    # A shorter render in worker processes gives exactly the first frames of the in-process render.
    render_sequence(tmp_path, SynthParams(frames=8, route="short"), workers=2, progress=False)
    for sub in ("image_0", "image_1"):
        for i in range(8):
            a = (rendered / "sequences" / "00" / sub / f"{i:06d}.png").read_bytes()
            b = (tmp_path / "sequences" / "00" / sub / f"{i:06d}.png").read_bytes()
            assert a == b, f"{sub}/{i:06d}.png differs"
    first = json.loads((rendered / "sequences" / "00" / "vehicles.json").read_text())
    second = json.loads((tmp_path / "sequences" / "00" / "vehicles.json").read_text())
    assert first["vehicles"] == second["vehicles"]
    assert all(first["frames"][str(i)] == second["frames"][str(i)] for i in range(8))


def test_other_seed_other_town(town_and_route) -> None:
    town, route = town_and_route
    other = generate_town(route, seed=1)
    assert [b.height for b in other.buildings] != [b.height for b in town.buildings]


def test_vehicle_boxes_lie_inside_the_image(rendered: Path) -> None:
    doc = json.loads((rendered / "sequences" / "00" / "vehicles.json").read_text())
    ids = {v["id"]: v for v in doc["vehicles"]}
    assert ids and all(v["class"] in ("car", "truck") and len(v["size"]) == 3 for v in ids.values())
    ids.update({s["id"]: s for s in doc["signs"]})
    assert all(s["class"] == "stop sign" for s in doc["signs"])
    assert sorted(int(k) for k in doc["frames"]) == list(range(FRAMES))
    boxes = [b for frame in doc["frames"].values() for b in frame]
    assert boxes, "no vehicle visible in the first frames of the short route"
    for b in boxes:
        x1, y1, x2, y2 = b["box"]
        assert 0 <= x1 < x2 <= 1241 and 0 <= y1 < y2 <= 376
        assert 0 < b["visible_fraction"] <= 1 and b["class"] == ids[b["id"]]["class"]


def test_disparity_matches_rendered_depth(town_and_route) -> None:
    """Block matching on a rendered pair agrees with fx * b / Z from the renderer's depth."""
    town, route = town_and_route
    cam = KITTI_CAMERA
    renderer = Renderer(town, cam)
    pose = route.poses[30]
    left = renderer.render(pose, with_depth=True)
    right = renderer.render(right_pose(pose, cam.baseline))
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=128,
        blockSize=7,
        P1=8 * 49,
        P2=32 * 49,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=2,
    )
    disp = sgbm.compute(left.image, right.image).astype(np.float32) / 16.0
    expected = cam.fx * cam.baseline * left.inv_depth
    valid = (disp > 1) & (left.inv_depth > 0) & (expected < 120)
    valid[:, :140] = False  # no right-image counterpart near the left border
    assert valid.mean() > 0.3
    err = np.abs(disp[valid] - expected[valid])
    assert np.median(err) < 0.5 and np.mean(err < 1.5) > 0.85


def test_rendered_vehicle_box_matches_projection(town_and_route) -> None:
    """A ground-truth box contains the projection of its vehicle's centre."""
    town, route = town_and_route
    renderer = Renderer(town)
    cam = KITTI_CAMERA
    seen = 0
    for f in range(0, 120, 10):
        pose = route.poses[f]
        world_to_cam = np.linalg.inv(pose)
        for v in renderer.render(pose).vehicles:
            if v.visible_fraction < 0.9 or v.cls == "stop sign":  # a sign's box is its plate, above its centre
                continue
            veh = town.vehicles[v.id]
            centre = world_to_cam @ np.array(
                [veh.position[0], veh.position[1] - veh.size[2] / 2, veh.position[2], 1.0]
            )
            u = cam.fx * centre[0] / centre[2] + cam.cx
            w = cam.fy * centre[1] / centre[2] + cam.cy
            x1, y1, x2, y2 = v.box
            assert x1 <= u <= x2 and y1 <= w <= y2
            seen += 1
    assert seen > 0


@pytest.mark.slow  # over 10 s on the shared 2-core machine: out of the fast loop
def test_cache_reuse_and_force(tmp_path: Path) -> None:
    params = SynthParams(frames=3, seed=5, sequence="07", route="short")
    first = render_sequence(tmp_path, params, workers=1, progress=False)
    png = tmp_path / "sequences" / "07" / "image_0" / "000000.png"
    stamp = png.stat().st_mtime_ns
    again = render_sequence(tmp_path, params, workers=1, progress=False)
    assert not first.reused and again.reused and png.stat().st_mtime_ns == stamp
    forced = render_sequence(tmp_path, params, force=True, workers=1, progress=False)
    assert not forced.reused and png.stat().st_mtime_ns != stamp
    assert png.read_bytes() == (tmp_path / "sequences" / "07" / "image_0" / "000000.png").read_bytes()
    # Other parameters give another manifest, so they do not match the cache.
    other_seed = SynthParams(frames=3, seed=6, sequence="07", route="short")
    other_route = SynthParams(frames=3, seed=5, sequence="07")
    for other in (other_seed, other_route):
        assert manifest_for(other, 3, KITTI_CAMERA) != manifest_for(params, 3, KITTI_CAMERA)
    # A missing file invalidates the cache: re-rendered, and the file is back.
    missing = tmp_path / "sequences" / "07" / "image_1" / "000002.png"
    missing.unlink()
    assert not render_sequence(tmp_path, params, workers=1, progress=False).reused
    assert missing.is_file()


def test_cli_reuses_and_rejects_bad_input(tmp_path: Path, capsys) -> None:
    args = ["--out", str(tmp_path), "--route", "short", "--frames", "2", "--workers", "1", "--quiet"]
    assert synth_main(args) == 0
    assert synth_main(args) == 0
    assert "reused" in capsys.readouterr().out
    assert json.loads((tmp_path / "sequences" / "00" / "manifest.json").read_text())["params"]["route"] == "short"
    assert synth_main(["--out", str(tmp_path), "--poses", str(tmp_path / "nope.txt")]) == 2
    assert "poses file not found" in capsys.readouterr().err
    assert synth_main(["--out", str(tmp_path), "--sequence", "7"]) == 2
    with pytest.raises(SystemExit):  # argparse refuses a route it does not know
        synth_main(["--out", str(tmp_path), "--route", "loop"])
    capsys.readouterr()
    assert synth_main(["--out", str(tmp_path), "--route", "short", "--poses", str(tmp_path / "nope.txt")]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_bad_parameters_raise_clear_errors(town_and_route) -> None:
    with pytest.raises(SynthError, match="two digits"):
        SynthParams(sequence="x1").validate()
    with pytest.raises(SynthError, match="every"):
        SynthParams(every=0).validate()
    with pytest.raises(SynthError, match="vehicles"):
        SynthParams(vehicles=-1).validate()
    with pytest.raises(SynthError, match="unknown route 'loop'"):
        SynthParams(route="loop").validate()
    with pytest.raises(RouteError, match="built-in routes: default, short"):
        named_route("loop")
    with pytest.raises(RouteError, match="revisit"):
        short_route(revisit=0.0)
    with pytest.raises(RouteError, match="block"):
        builtin_route(block=10.0)
    with pytest.raises(ValueError, match="4x4"):
        Renderer(town_and_route[0]).render(np.eye(3))


def test_builtin_route_revisits_places() -> None:
    route = builtin_route()
    assert 300 <= len(route.poses) <= 400
    pos = route.positions
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))))
    # Pairs of frames more than 60 m of driving apart that are less than 2 m apart in space.
    far_apart = np.abs(arc[:, None] - arc[None, :]) > 60.0
    dist = np.linalg.norm(pos[:, None] - pos[None, :], axis=2)
    assert dist[far_apart].min() < 2.0
    # The revisit is long (a loop closure over many frames), not one crossing.
    assert np.count_nonzero((dist < 2.0).any(axis=1) & far_apart.any(axis=1)) > 30


def _revisits(route, min_gap: float, radius: float) -> np.ndarray:
    """Per frame: is there a frame more than ``min_gap`` m of driving away within ``radius`` m, heading the
    same way (within 10 degrees)? The same-direction pass is what a loop closure needs."""
    pos = route.positions
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))))
    fwd = route.poses[:, [0, 2], 2]
    far_apart = np.abs(arc[:, None] - arc[None, :]) > min_gap
    close = np.linalg.norm(pos[:, None] - pos[None, :], axis=2) < radius
    same_way = fwd @ fwd.T > np.cos(np.radians(10.0))
    return (far_apart & close & same_way).any(axis=1), arc


def test_short_route_revisits_places() -> None:
    route = short_route()
    assert 150 <= len(route.poses) <= 200
    revisit, arc = _revisits(route, min_gap=60.0, radius=1.0)
    second = revisit & (np.arange(len(revisit)) > len(revisit) // 2)
    # About 40 m driven again in the same direction, at the end of the drive, over many frames.
    assert np.ptp(arc[second]) > 35.0 and np.count_nonzero(second) > 40
    assert second[-1]
    # Between the passes, the car goes once round a block: the path's heading turns a full circle.
    heading = np.unwrap(np.arctan2(route.poses[:, 0, 2], route.poses[:, 2, 2]))
    start_of_revisit = int(np.argmax(second))
    assert abs(heading[start_of_revisit] - heading[0]) == pytest.approx(2 * np.pi, abs=0.3)
    # It is the same town style: the streets of two blocks, like the default route.
    assert len(route.streets) == len(builtin_route().streets)


def test_long_route_is_over_a_minute_and_begins_with_the_default_drive() -> None:
    route, default = long_route(), builtin_route()
    assert len(route.poses) >= 600  # 60 s at 10 Hz: the fault test at camera rate needs it
    assert np.allclose(route.poses[: len(default.poses) // 2], default.poses[: len(default.poses) // 2])
    revisit, _ = _revisits(route, min_gap=60.0, radius=1.0)
    assert np.count_nonzero(revisit) > 200  # every street is driven at least twice
    steps = np.linalg.norm(np.diff(route.positions, axis=0), axis=1)
    assert steps.max() < 1.3  # no jump: at most 12 m/s at 10 Hz
    assert len(route.streets) == len(default.streets)
    assert named_route("long").poses.shape == route.poses.shape


def test_occlusion_culling_keeps_the_image(town_and_route, monkeypatch) -> None:
    """Skipping facade quads that later ones paint over gives the same image as drawing them all."""
    town, route = town_and_route
    renderer = Renderer(town)
    for f in (20, 90):
        culled = renderer.render(route.poses[f], noise_seed=3).image
        with monkeypatch.context() as m:
            m.setattr(render, "_unhidden", lambda quads, width, height: quads)
            full = renderer.render(route.poses[f], noise_seed=3).image
        assert np.array_equal(culled, full)


def test_route_follows_kitti_poses_file() -> None:
    poses_file = require_shared("data", "kitti-gt", "poses", "07.txt")
    route = route_from_kitti_poses(poses_file, every=4, frames=40)
    assert len(route.poses) == 40 and np.allclose(route.poses[0], np.eye(4))
    assert route.streets and route.length > 50
    town = generate_town(route, seed=0)
    assert town.buildings
    # Buildings stay off the road and pavement: no footprint corner within 5 m of the driven path.
    corners = np.concatenate([b.footprint for b in town.buildings])
    gap = np.linalg.norm(corners[:, None] - route.positions[None], axis=2).min()
    assert gap > 5.0  # facades start 7.6 m from the street centre, the car drives 1.75 m right of it


def test_stop_signs_stand_before_junctions_and_the_detector_finds_them(town_and_route) -> None:
    """Real detector on rendered frames: a near, unhidden stop sign's true box (its plate) is detected."""
    from services.detector.detect import Detector, box_iou

    town, route = town_and_route
    plates = [s for s in town.signs if s.cls == "stop sign"]
    assert plates and len(town.signs) == 2 * len(plates)  # each sign: plate + pole
    assert {s.id for s in town.signs}.isdisjoint(v.id for v in town.vehicles)
    renderer = Renderer(town)
    detector = Detector(threads=1, classes=("stop sign",))
    near = found = 0
    for pose in route.poses[::2]:
        frame = renderer.render(pose)
        assert all(v.cls != "sign pole" for v in frame.vehicles)
        signs = [v for v in frame.vehicles if v.cls == "stop sign" and v.visible_fraction > 0.9
                 and v.box[2] - v.box[0] >= 70]
        if not signs:
            continue
        boxes = np.array([d.box for d in detector.detect(frame.image)]).reshape(-1, 4)
        for sign in signs:
            near += 1
            found += int(len(boxes) > 0 and box_iou(np.array(sign.box, float), boxes).max() >= 0.5)
    assert near >= 2 and found >= 0.7 * near, (found, near)


def test_near_stop_signs_get_a_stereo_point_at_their_true_range(town_and_route) -> None:
    """Real detector + the detector's stereo box point on rendered pairs: a near stop sign's plate is placed
    at its true range (what makes it a place-map landmark), and its box-size check accepts it."""
    from services.detector.detect import Detector, box_iou
    from services.detector.sightings import TYPICAL_HEIGHT, locate, plausible_range

    town, route = town_and_route
    cam = KITTI_CAMERA
    renderer = Renderer(town, cam)
    detector = Detector(threads=1, classes=("stop sign",))
    ranges = []
    for pose in route.poses[::2]:
        left = renderer.render(pose)
        signs = [v for v in left.vehicles if v.cls == "stop sign" and v.visible_fraction > 0.9
                 and v.box[2] - v.box[0] >= 50]
        if not signs:
            continue
        right = renderer.render(right_pose(pose, cam.baseline))
        located = locate(detector.detect(left.image), left.image, right.image, cam)
        world_to_cam = np.linalg.inv(pose)
        for sign in signs:
            matches = [d for d in located if box_iou(np.array(sign.box, float), np.array([d.box]))[0] >= 0.5]
            if not matches or matches[0].point is None:
                continue
            true_z = (world_to_cam @ np.array([*town.signs[sign.id - town.signs[0].id].position, 1.0]))[2]
            ranges.append((matches[0].point[2], true_z))
            assert plausible_range("stop sign", matches[0].box, matches[0].point[2], cam.fy)
    assert "stop sign" in TYPICAL_HEIGHT
    assert len(ranges) >= 2, ranges
    for measured, true in ranges:  # the plate is 5 cm thick: stereo sees its face, the truth its centre
        assert abs(measured - true) <= 0.1 * true + 0.3, (measured, true)
