"""The camera sources on their real data (../shared, skipped without it) and on bags made here.

- each kind opened from its real files: KITTI raw (with its OXTS packets as GNSS fixes), KITTI odometry,
  EuRoC (rectification computed from sensor.yaml, IMU batches);
- the bag round trip: a rosbag2 written here from kitti-raw-0926 frames (Image + CameraInfo) gives the same
  keyframes and edges as the KITTI-folder run of the same frames, rectified (exactly) and raw (distortion
  applied with a made-up plumb_bob D and removed by the reader: same keyframes and edges, edge lengths
  within 2 %, keyframe positions within 1 % of the path length);
- EuRoC through ``mopp slam-offline --source``: every frame tracked, a plausible scale;
- bad input, one clear line each naming the file or topic, the rest still plays.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.slam.system import SlamRun, run_sequence
from services.slam.tracking import TrackingState
from shared.camera_source import CameraSource, SourceError
from shared.sources.detect import open_source, source_kind
from shared.sources.euroc import EurocSource
from shared.sources.kitti import KittiSource
from tests.conftest import require_shared

rosbags = pytest.importorskip("rosbags", reason="rosbags is the optional extra '.[ros2]'")

from mopp import camera_bag  # noqa: E402
from shared.sources.rosbag import RosbagSource  # noqa: E402 - after the skip

ROUND_TRIP_FRAMES = 40
RAW_EDGE_TOLERANCE = 0.02  # relative: a raw bag's edge lengths against the KITTI folder's (two interpolations)
RAW_POSE_TOLERANCE = 0.01  # of the path length: a raw bag's keyframe positions against the KITTI folder's
# (measured: 0.8 % on edge lengths, 0.098 m on positions over the 24.8 m of the 40 frames)
EUROC_PATH_MAX_M = 1.0  # "well under 1 m in 2.5 s": the drone barely moves in these frames


def raw_0926() -> Path:
    return require_shared("data", "kitti-raw-0926", "sequences", "r0926")


def euroc() -> Path:
    return require_shared("data", "euroc-v101-mini")


def vertical_disparity(left: np.ndarray, right: np.ndarray) -> float:
    """Median |dy| of good ORB matches between the two images (0 for a rectified pair)."""
    orb = cv2.ORB_create(1000)
    kl, dl = orb.detectAndCompute(left, None)
    kr, dr = orb.detectAndCompute(right, None)
    matches = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr) if m.distance < 30]
    return float(np.median([abs(kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1]) for m in matches]))


# --- each kind on its real data -------------------------------------------------------------------


def test_kitti_raw_folder_with_its_oxts_packets_as_gnss_fixes() -> None:
    source = open_source(raw_0926())
    assert isinstance(source, CameraSource) and source.kind == "kitti" and source.sequence == "r0926"
    assert len(source) == 200 and (source.calibration.width, source.calibration.height) == (1242, 375)
    assert source.calibration.baseline == pytest.approx(0.537, abs=1e-3)
    assert 9.5 < source.rate_hz < 10.5
    fixes = source.gnss()
    assert len(fixes) == 332 and fixes == sorted(fixes, key=lambda f: f.timestamp)
    assert fixes[0].latitude == pytest.approx(49.0324, abs=1e-3) and 0 < fixes[0].accuracy < 1
    assert fixes[-1].timestamp <= source.timestamps[-1] + 0.5
    assert source.imu() == [] and source.warnings == []


def test_kitti_odometry_folder_without_gnss() -> None:
    source = open_source(require_shared("data", "kitti-mini", "sequences", "06"), start=5, end=15)
    assert source.kind == "kitti" and len(source) == 10 and list(source.frame_indices) == list(range(5, 15))
    assert source.gnss() == [] and source.read(0)[0].shape == (source.calibration.height, source.calibration.width)


def test_euroc_calibration_rectification_and_imu() -> None:
    for path in (euroc(), euroc() / "mav0"):  # mav0/ or its parent
        assert source_kind(path) == "euroc"
    source = open_source(euroc())
    camera = source.calibration
    assert (camera.width, camera.height) == (752, 480) and source.rate_hz == 20.0 and len(source) == 50
    assert camera.baseline == pytest.approx(0.110, abs=0.002) and camera.fx == pytest.approx(436, abs=3)
    assert source.timestamps[0] == 0.0 and source.timestamps[-1] == pytest.approx(2.45, abs=0.01)
    left, right = source.read(10)
    raw_left, raw_right = (cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in source._pairs[10][1:])
    assert vertical_disparity(left, right) < 0.5 < 3.0 < vertical_disparity(raw_left, raw_right)
    batches = source.imu()
    samples = np.concatenate([b.timestamps for b in batches])
    assert len(samples) >= 490 and np.all(np.diff(samples) > 0)  # 200 Hz over the 2.5 s
    assert np.median(np.linalg.norm(np.concatenate([b.accel for b in batches]), axis=1)) == pytest.approx(9.8, abs=0.5)


def test_euroc_through_slam_offline_tracks_every_frame_with_a_plausible_scale(tmp_path, capsys) -> None:
    from mopp.slam_offline import main
    from services.slam.evaluation import path_length
    from shared.kitti import read_poses_file

    assert main(["--source", str(euroc()), "--out", str(tmp_path), "--no-progress", "--no-loop-closing"]) == 0
    summary = capsys.readouterr().err
    assert "50 frames" in summary and "0 frames not tracked OK" in summary
    poses = read_poses_file(tmp_path / "trajectory.txt")
    assert len(poses) == 50
    assert path_length(poses) < EUROC_PATH_MAX_M and np.linalg.norm(poses[-1][:3, 3]) < EUROC_PATH_MAX_M


# --- the bag round trip ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_40() -> KittiSource:
    return KittiSource.open(raw_0926(), 0, ROUND_TRIP_FRAMES)


def offline_slam(source) -> SlamRun:
    """What ``mopp slam-offline`` runs: the front end and the (synchronous) back end with its final optimisation."""
    from services.slam.backend import BackendCore

    return run_sequence(source, backend=BackendCore(source.calibration), progress=False)


@pytest.fixture(scope="module")
def kitti_run(kitti_40) -> SlamRun:
    return offline_slam(kitti_40)


def keyframe_summary(run: SlamRun) -> tuple[list[int], list[tuple[str, int, int]], np.ndarray, np.ndarray]:
    return ([kf.frame_index for kf in run.keyframes], [(e.kind, e.a, e.b) for e in run.edges],
            np.array([e.distance for e in run.edges]),
            np.array([np.asarray(run.keyframe_poses[kf.id])[:3, 3] for kf in run.keyframes]))


@pytest.mark.parametrize("raw,storage", [pytest.param(False, "mcap", id="rectified-mcap"),
                                         pytest.param(True, "db3", id="raw-db3", marks=pytest.mark.slow)])
def test_a_bag_of_the_frames_gives_the_kitti_folders_keyframes_and_edges(tmp_path, kitti_40, kitti_run, raw,
                                                                         storage) -> None:
    bag = camera_bag.write_bag(tmp_path / "bag", kitti_40, ROUND_TRIP_FRAMES, raw=raw, storage=storage)
    [storage_file] = bag.glob(f"*.{storage}")
    assert source_kind(storage_file) == "rosbag"  # the storage file stands for its folder
    with open_source(bag) as source:
        assert source.kind == "rosbag" and (source.rectifier is not None) == raw and source.warnings == []
        assert source.calibration == kitti_40.calibration
        np.testing.assert_allclose(source.timestamps, kitti_40.timestamps - kitti_40.timestamps[0], atol=1e-6)
        run = offline_slam(source)
    assert all(state is TrackingState.OK for state in run.states)
    frames, edges, distances, positions = keyframe_summary(run)
    want_frames, want_edges, want_distances, want_positions = keyframe_summary(kitti_run)
    assert len(want_frames) >= 5 and frames == want_frames and edges == want_edges
    if raw:
        np.testing.assert_allclose(distances, want_distances, rtol=RAW_EDGE_TOLERANCE)
        assert np.abs(positions - want_positions).max() < RAW_POSE_TOLERANCE * want_distances.sum()
    else:  # the same pixels: the same numbers
        np.testing.assert_allclose(distances, want_distances, rtol=0, atol=1e-9)


# --- bag contents: encodings, topics, GNSS ---------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_4() -> KittiSource:
    return KittiSource.open(raw_0926(), 0, 4)


@pytest.mark.parametrize("encoding,compressed", [("mono16", None), ("bgr8", None), ("rgb8", None),
                                                 (None, "png"), (None, "jpeg")])
def test_bag_encodings_read_as_the_same_grey_images(tmp_path, kitti_4, encoding, compressed) -> None:
    bag = camera_bag.write_bag(tmp_path / "bag", kitti_4, 4, encoding=encoding or "mono8", compressed=compressed)
    with RosbagSource.open(bag) as source:
        left, right = source.read(2)
    want_left, _ = kitti_4.read(2)
    tolerance = 3.0 if compressed == "jpeg" else 0.6  # jpeg is lossy; colour -> grey rounds
    assert left.shape == want_left.shape and np.abs(left.astype(int) - want_left).mean() < tolerance


def test_topics_found_by_name_or_given_and_navsat_read(tmp_path, kitti_4) -> None:
    bag = camera_bag.write_bag(tmp_path / "bag", kitti_4, 4, gnss=True,
                                 topics=("/cam_a/image", "/cam_b/image"))  # no left/right in the names
    with RosbagSource.open(bag) as source:  # found by the camera_info frame ids camera_left/camera_right
        assert len(source) == 4
        fixes = source.gnss()
    assert [round(f.timestamp, 6) for f in fixes] == [round(t - kitti_4.timestamps[0], 6) for t in kitti_4.timestamps]
    assert fixes[0].latitude == 49.0 and fixes[0].accuracy == pytest.approx(0.3)
    with pytest.raises(SourceError, match="swapped"):  # the left camera's P holds no baseline
        RosbagSource.open(bag, "/cam_b/image", "/cam_a/image")


# --- bad input ------------------------------------------------------------------------------------


def write_messages(path: Path, messages: list[tuple[str, str, int, bytes]]) -> Path:
    """A rosbag2 (mcap) of ``(topic, msgtype, log time ns, CDR bytes)``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = camera_bag.store()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, msgtype, ns, data in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(connections[topic], ns, data)
    return path


def stereo_messages(source, count: int, *, right_shift_s: float = 0.0, encodings: dict[int, str] | None = None,
                    corrupt: tuple[int, ...] = (), info: bool = True, info_size: tuple[int, int] | None = None):
    """The messages of a stereo bag of ``source``'s first ``count`` pairs, with the faults asked for."""
    ts = camera_bag.store()
    messages = []
    for i in range(count):
        stamp = 1.7e9 + float(source.timestamps[i])
        for side, grey, right in zip(("left", "right"), source.read(i), (False, True)):
            when = stamp + (right_shift_s if right else 0.0)
            ns = int(round(when * 1e9))
            encoding = (encodings or {}).get(i, "mono8") if not right else "mono8"
            data = bytes(ts.serialize_cdr(camera_bag.image_msg(ts, when, f"camera_{side}", grey, encoding),
                                          "sensor_msgs/msg/Image"))
            if i in corrupt and not right:
                data = data[:40]  # cut short: no image behind the header
            messages.append((f"/stereo/{side}/image_raw", "sensor_msgs/msg/Image", ns, data))
            if info:
                msg = camera_bag.camera_info_msg(ts, when, f"camera_{side}", source.calibration, right,
                                                   size=info_size)
                messages.append((f"/stereo/{side}/camera_info", "sensor_msgs/msg/CameraInfo", ns,
                                 bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))))
    return messages


def slam_offline_lines(path: Path, out: Path, capsys) -> tuple[int, list[str]]:
    from mopp.slam_offline import main

    code = main(["--source", str(path), "--out", str(out), "--no-progress", "--no-loop-closing"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, [line for line in err.splitlines() if line.strip()]


def test_a_bag_without_images_is_one_line(tmp_path, capsys) -> None:
    ts = camera_bag.store()
    fix = bytes(ts.serialize_cdr(camera_bag.navsat_msg(ts, 1.7e9, 49.0, 8.4, 100.0), "sensor_msgs/msg/NavSatFix"))
    bag = write_messages(tmp_path / "bag", [("/gps/fix", "sensor_msgs/msg/NavSatFix", 1, fix)])
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and "no image topic" in lines[0] and str(bag) in lines[0]


def test_a_bag_without_camera_info_is_one_line_naming_the_topic(tmp_path, kitti_4, capsys) -> None:
    bag = write_messages(tmp_path / "bag", stereo_messages(kitti_4, 4, info=False))
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and "no camera_info for /stereo/left/image_raw" in lines[0]


def test_mismatched_stamps(tmp_path, kitti_4, capsys) -> None:
    bag = write_messages(tmp_path / "bag", stereo_messages(kitti_4, 4, right_shift_s=5.0))  # another clock
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and "mismatched stamps" in lines[0] and "/stereo/right/image_raw" in lines[0]


def test_unpaired_frames_are_counted_and_the_rest_plays(tmp_path, kitti_4) -> None:
    messages = stereo_messages(kitti_4, 4)
    messages = [m for m in messages if not (m[0] == "/stereo/right/image_raw" and m[2] == messages[4][2])]
    with RosbagSource.open(write_messages(tmp_path / "bag", messages)) as source:
        assert len(source) == 3
        [line] = source.warnings
    assert "1 frame(s) of /stereo/left/image_raw / /stereo/right/image_raw have no partner" in line


def test_an_unknown_encoding_and_a_corrupt_message_skip_their_frames_only(tmp_path, kitti_4, capsys) -> None:
    bag = write_messages(tmp_path / "bag", stereo_messages(kitti_4, 4, encodings={1: "yuv422"}, corrupt=(2,)))
    with RosbagSource.open(bag) as source:
        assert len(source) == 2 and list(source.timestamps) == [0.0, pytest.approx(kitti_4.timestamps[3])]
        assert source.read(1)[0].shape == (375, 1242)
        warnings = source.warnings
    assert any("/stereo/left/image_raw: 1 frame(s) skipped: encoding 'yuv422' is not supported" in w
               for w in warnings)
    assert any("/stereo/left/image_raw: 1 frame(s) skipped: corrupt message" in w for w in warnings)
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 0 and sum("warning:" in line for line in lines) == len(warnings) == 3  # + the unpaired count
    assert "2 frames" in lines[-1]


def test_a_camera_info_that_disagrees_with_the_images(tmp_path, kitti_4, capsys) -> None:
    bag = write_messages(tmp_path / "bag", stereo_messages(kitti_4, 3, info_size=(1241, 376)))
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1
    assert "no usable image on /stereo/left/image_raw" in lines[0]
    assert "disagrees with its camera_info (1241x376)" in lines[0]


def euroc_copy(tmp_path: Path, frames: int = 6) -> Path:
    """``tmp_path/mav0`` with the mini set's yaml and csv files copied and its first PNGs linked."""
    mav0 = tmp_path / "mav0"
    for side in ("cam0", "cam1"):
        (mav0 / side / "data").mkdir(parents=True)
        for name in ("data.csv", "sensor.yaml"):
            shutil.copy(euroc() / "mav0" / side / name, mav0 / side / name)
        for png in sorted((euroc() / "mav0" / side / "data").glob("*.png"))[:frames]:
            (mav0 / side / "data" / png.name).symlink_to(png)
    return mav0


def test_an_euroc_data_csv_naming_a_missing_png(tmp_path) -> None:
    mav0 = euroc_copy(tmp_path)
    missing = sorted((mav0 / "cam1" / "data").glob("*.png"))[3]
    missing.unlink()
    source = EurocSource.open(tmp_path)
    assert len(source) == 5  # 6 linked, one gone; the other 44 rows of data.csv name missing PNGs too
    assert any(f"{mav0 / 'cam1' / 'data.csv'} names 45 missing PNG(s)" in w for w in source.warnings)
    assert source.imu() == []  # no imu0 here
    assert source.read(4)[0].shape == (480, 752)


def test_not_a_source_is_one_line(tmp_path, capsys) -> None:
    code, lines = slam_offline_lines(tmp_path, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and "not a camera source" in lines[0]


def test_a_corrupt_euroc_sensor_yaml_is_one_line_and_a_corrupt_imu_table_only_a_warning(tmp_path, capsys) -> None:
    mav0 = euroc_copy(tmp_path)
    (mav0 / "imu0").mkdir()
    (mav0 / "imu0" / "data.csv").write_text("#timestamp\n1403715273262142976,0.1,0.2,oops\n")
    source = EurocSource.open(mav0)
    assert len(source) == 6 and source.imu() == []
    assert any(str(mav0 / "imu0" / "data.csv") in w and "no IMU samples" in w for w in source.warnings)
    (mav0 / "cam1" / "sensor.yaml").write_text("%YAML:1.0\nintrinsics: [1, 2\n")
    code, lines = slam_offline_lines(mav0, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and str(mav0 / "cam1" / "sensor.yaml") in lines[0]


def test_a_bag_with_a_corrupt_metadata_file_is_one_line(tmp_path, kitti_4, capsys) -> None:
    bag = camera_bag.write_bag(tmp_path / "bag", kitti_4, 2)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    code, lines = slam_offline_lines(bag, tmp_path / "out", capsys)
    assert code == 2 and len(lines) == 1 and "not a readable rosbag2" in lines[0] and str(bag) in lines[0]


def test_frames_and_side_streams_merge_in_time_order() -> None:
    from shared.camera_source import merge_streams

    for source in (open_source(raw_0926(), end=30), open_source(euroc(), end=20)):
        items = list(merge_streams(source))
        times = [t for t, _, _ in items]
        assert times == sorted(times)
        kinds = {kind for _, kind, _ in items}
        assert kinds == {"frame", "gnss" if source.kind == "kitti" else "imu"}
        assert [item for _, kind, item in items if kind == "frame"] == list(range(len(source)))


def test_camera_infos_that_cannot_be_one_rectified_stereo_pair_are_refused_naming_the_topics(kitti_4) -> None:
    from dataclasses import replace

    from shared.sources.ros_image import CameraInfo, stereo_camera

    ts = camera_bag.store()
    left, right = (CameraInfo.from_msg(camera_bag.camera_info_msg(ts, 0.0, f"cam_{s}", kitti_4.calibration, s == "r",
                                                                    d=camera_bag.PLUMB_BOB_D)) for s in "lr")
    camera, rectifier = stereo_camera(left, right, "/l/camera_info", "/r/camera_info")
    assert rectifier is not None and camera == kitti_4.calibration  # raw: rectified by the reader
    bad_p = right.P.copy()
    bad_p[0, 0] += 5.0
    cases = {"distortion model 'equidistant' is not supported": (replace(left, model="equidistant"), right),
             "the rectified projections P differ": (left, replace(right, P=bad_p)),
             "camera_info is 1242x375 but /r/camera_info's is 1241x375": (left, replace(right, width=1241))}
    for message, (a, b) in cases.items():
        with pytest.raises(SourceError, match=message.replace("(", r"\(").replace(")", r"\)")):
            stereo_camera(a, b, "/l/camera_info", "/r/camera_info")


def test_a_truncated_kitti_sequence_folder_names_what_is_missing(tmp_path, capsys) -> None:
    from tests.test_kitti_dataset import make_layout

    folder = make_layout(tmp_path, frames=3)
    (folder / "calib.txt").unlink()
    code, lines = slam_offline_lines(folder, tmp_path / "out", capsys)
    assert code == 2 and lines == [f"error: missing file {folder / 'calib.txt'}"]
