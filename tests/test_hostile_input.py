"""Issue 22: hostile numbers and unbounded reads, refused at the contract or at the tool, in one line.

Each test here failed on the code before the fix (checked against main in a second worktree).
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys

import numpy as np
import pytest
from multidict import MultiDict

from mopp.detect import main as detect_main
from mopp.detect import read_image
from mopp.pareto_cli import main as pareto_main
from mopp.web.server import plan_selector_from_query
from services.detector.counting import EdgeCounter
from services.detector.pipeline import CountingPipeline
from services.planner.map.graph import Counts, MapGraph, MapKeyframe
from services.planner.map.state import PlannerState
from services.planner.requests import PlanRequestError, parse_plan_request, run_plan
from services.replay.service import replay_rate
from shared import edgefile
from shared.messages import (
    MAX_CLASSES,
    Calibration,
    EdgeCounts,
    EndOfSequence,
    KeyframeEvent,
    LoopEvent,
    MessageError,
    PosesEvent,
    Sighting,
    SlamStatus,
    StereoFrame,
    decode,
)
from shared.store import MessageStore


def pose_at(x: float, z: float) -> list[float]:
    return [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, z]


def refused(message) -> str:
    with pytest.raises(MessageError) as caught:
        decode(type(message), message.encode())
    return str(caught.value)


# --- item 1: physical ranges at the contract --------------------------------------------------------------


@pytest.mark.parametrize("message", [
    KeyframeEvent(1, 10, 1.0, pose_at(1e200, 0.0), 0, 5, 1.0),
    KeyframeEvent(1, 10, 1.0, pose_at(0.0, -2e7), 0, 5, 1.0),
    KeyframeEvent(1, 10, 1.0, [1e9, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], 0, 5, 1.0),  # not a rotation
    KeyframeEvent(1, 10, 1.0, pose_at(0.0, 0.0), 0, 5, 1e200),
    KeyframeEvent(10**12, 10, 1.0, pose_at(0.0, 0.0), None, None, 0.0),
    LoopEvent(1, 5, pose_at(1e200, 0.0), 50, 2.0),
    LoopEvent(1, 5, pose_at(0.0, 0.0), 50, 1e300),
    PosesEvent(3, [1], [pose_at(0.0, 1e200)]),
    PosesEvent(3, [-1], [pose_at(0.0, 0.0)]),
], ids=["x 1e200", "z -2e7", "rotation 1e9", "distance 1e200", "id 1e12", "loop pose", "loop distance",
        "poses 1e200", "poses id -1"])
def test_positions_distances_and_ids_out_of_physical_range_are_refused(message):
    assert "must" in refused(message)


@pytest.mark.parametrize("timestamp", [math.nan, math.inf, -math.inf, 1e200])
def test_keyframe_and_frame_timestamps_must_be_finite_seconds(timestamp):
    assert "timestamp" in refused(KeyframeEvent(1, 10, timestamp, pose_at(0, 0), None, None, 0.0))
    assert "timestamp" in refused(StereoFrame("00", 3, timestamp, 4, 2, bytes(8), bytes(8)))


def sighting(point: list[float]) -> Sighting:
    return Sighting(1, "car", 1, 2, [point])


@pytest.mark.parametrize("point", [[5, 1e200, 0.0, 8.0], [5, 0.0, 0.0, 2e4], [-1, 0.0, 0.0, 8.0],
                                   [1e12, 0.0, 0.0, 8.0]],
                         ids=["x 1e200", "depth 2e4", "frame -1", "frame 1e12"])
def test_a_sighting_point_out_of_range_is_refused(point):
    assert "sighting point" in refused(EdgeCounts(1, 2, {"car": 1}, "tracked", 3, 0, sightings=[sighting(point)]))


def test_values_inside_the_ranges_still_pass():
    for message in (KeyframeEvent(1, 10, 1e9, pose_at(-9e6, 9e6), 0, 5, 9e6),
                    EdgeCounts(1, 2, {"car": 1}, "tracked", 3, 0, sightings=[sighting([5, -80.0, 2.0, 9000.0])]),
                    EndOfSequence("00", 0, -1), SlamStatus(-1, "lost", "")):
        assert decode(type(message), message.encode()) == message


def test_a_stored_row_out_of_range_is_held_back_on_recovery_and_the_planner_keeps_planning(tmp_path):
    store = MessageStore(tmp_path / "planner.sqlite")
    for i in range(4):  # a chain 0-1-2-3 stored as the planner stores it
        prev = i - 1 if i else None
        store.put(f"keyframe/{i}", KeyframeEvent(i, 10 * i, float(i), pose_at(0.0, 2.0 * i), prev,
                                                 None if prev is None else 10 * prev, 2.0 if i else 0.0))
    # A row written before the contract had its ranges (encode does not validate): keyframe 4 at x = 1e200.
    store.put("keyframe/4", KeyframeEvent(4, 40, 4.0, pose_at(1e200, 8.0), 3, 30, 2.0))
    store.put("counts/3/4", EdgeCounts(3, 4, {"car": 1}, "tracked", 10, 0,
                                       sightings=[Sighting(1, "car", 3, 4, [[35, 1e200, 0.0, 5.0]])]))
    state = PlannerState(store=store)
    applied = state.recover()
    assert applied.bad == 2 and sorted(state.graph.keyframes) == [0, 1, 2, 3]
    state.graph.to_json()  # overflowed before ("floating point overflow"), as did every plan and the stats
    request = parse_plan_request({"start": "0", "goal": "3"}, state.graph)
    assert run_plan(state.graph, request)["paths"]
    assert state.stats()["graph"]["nodes"] == 4


# --- item 2: no loop over a range a message chose ----------------------------------------------------------


def test_an_end_of_sequence_far_ahead_is_refused_at_the_contract():
    assert "last_index" in refused(EndOfSequence("00", 10, 10**10))
    assert "frames" in refused(EndOfSequence("00", -5, 3))


class CallCountingCounter(EdgeCounter):
    """The real counter, counting the frames it is handed."""

    calls = 0

    def add_frame(self, frame_index, detections):
        self.calls += 1
        super().add_frame(frame_index, detections)


@pytest.mark.parametrize("jump", ["end", "keyframe"])
def test_an_index_jump_is_not_walked_frame_by_frame(jump):
    # 5 million frames ahead (the 1e8 froze the detector and grew it by 110 MB/s): the counter
    # is handed only the frames that arrived, whatever the jump.
    counter = CallCountingCounter()
    pipeline = CountingPipeline(counter)
    pipeline.add_keyframe(None, 0, 0)
    pipeline.add_frame(0, [])
    far = 5_000_000
    if jump == "end":
        pipeline.add_keyframe(0, 1, far)
        closed = pipeline.end_of_sequence(far)
    else:
        pipeline.add_frame(far, [])
        closed = pipeline.add_keyframe(0, 1, far)
    arrived = 1 if jump == "end" else 2
    assert [(c.a, c.b, c.frames_processed, c.frames_skipped) for c in closed] == [(0, 1, arrived, far + 1 - arrived)]
    assert counter.calls == arrived and pipeline.fed_up_to == far


# --- item 4: calibration -----------------------------------------------------------------------------------


@pytest.mark.parametrize("change", [{"fx": math.inf}, {"fy": math.inf}, {"cx": math.nan}, {"cy": math.inf},
                                    {"baseline": math.inf}, {"fx": 1e300}, {"width": 10**6}])
def test_a_calibration_with_non_finite_or_absurd_intrinsics_is_refused(change):
    fields = {"sequence": "00", "fx": 718.9, "fy": 718.9, "cx": 607.2, "cy": 185.2, "baseline": 0.54,
              "width": 1241, "height": 376, **change}
    refused(Calibration(**fields))


# --- item 6: unbounded reads -------------------------------------------------------------------------------


def test_pareto_refuses_an_endless_line_in_one_line():
    # /dev/zero grew mopp pareto to 8 GB in 6 s; now the first 64 KiB without a newline end it.
    process = subprocess.run([sys.executable, "-m", "mopp.cli", "pareto", "--edges", "/dev/zero", "--start", "0",
                              "--goal", "1"], capture_output=True, text=True, timeout=60,
                             preexec_fn=lambda: __import__("resource").setrlimit(
                                 __import__("resource").RLIMIT_AS, (3 << 30, 3 << 30)))
    assert process.returncode == 2, process.stderr[-500:]
    [line] = process.stderr.splitlines()
    assert "longer than 65536 bytes" in line


def test_pareto_refuses_a_file_over_the_size_limit(tmp_path, monkeypatch, capsys):
    path = tmp_path / "edges.csv"
    path.write_text("".join(f"{i},{i + 1},1.0\n" for i in range(200)))
    from services.planner.search import native

    monkeypatch.setattr(edgefile, "MAX_FILE_BYTES", 1000)
    monkeypatch.setattr(native, "MAX_FILE_BYTES", 1000)  # the numpy-free reader leaves it to the one above
    assert pareto_main(["--edges", str(path), "--start", "0", "--goal", "5"]) == 2
    assert "larger than" in capsys.readouterr().err


def test_pareto_refuses_a_header_declaring_absurdly_many_nodes(tmp_path, capsys):
    path = tmp_path / "edges.csv"
    path.write_text("# n=99999999999 m=1 k=1\n1,2,3\n")
    assert pareto_main(["--edges", str(path), "--start", "1", "--goal", "2"]) == 2
    assert "declares" in capsys.readouterr().err


def test_an_image_format_without_a_readable_size_is_refused_undecoded(tmp_path):
    hdr = tmp_path / "huge.hdr"  # a 9000x9000 Radiance header: OpenCV would allocate ~1 GB to decode it
    hdr.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 9000 +X 9000\n" + b"\x02\x02\x23\x28" * 64)
    image, problem = read_image(str(hdr))
    assert image is None and "size can be read before decoding" in problem


def test_a_six_byte_gif_is_one_line_not_a_traceback(tmp_path, capsys):
    gif = tmp_path / "tiny.gif"
    gif.write_bytes(b"GIF89a")
    assert detect_main([str(gif), "--threads", "1"]) == 1
    [line] = capsys.readouterr().err.splitlines()
    assert str(gif) in line and "cannot read image" in line


def test_a_real_tiff_is_still_read(tmp_path):
    import cv2

    path = tmp_path / "image.tiff"
    assert cv2.imwrite(str(path), np.zeros((37, 53, 3), np.uint8))
    assert read_image(str(path))[0].shape[:2] == (37, 53)


# --- item 7 ------------------------------------------------------------------------------------------------


def small_graph() -> MapGraph:
    graph = MapGraph()
    for i in range(3):
        graph.add_keyframe(MapKeyframe(i, 10 * i, float(i), pose_at(0.0, 2.0 * i)), i - 1 if i else None, 2.0)
    return graph


@pytest.mark.parametrize("xy", ["1e155,0", "0,-1e155", "2e7,0"])
def test_a_far_start_position_is_refused_not_an_internal_error(xy):
    with pytest.raises(PlanRequestError, match="must lie within"):
        parse_plan_request({"start_xy": xy, "goal": "2"}, small_graph())


def test_the_number_of_objectives_is_capped():
    graph = small_graph()
    for n in range(16):  # 16 messages of 16 new classes each once raised the objectives from 3 to 227
        graph.set_counts(0, 1, Counts({f"class{n}_{i}": 1 for i in range(16)}, revision=n))
    assert len(graph.objectives) == 1 + MAX_CLASSES
    assert graph.objectives[:3] == ("distance", "car", "truck")


def test_the_web_api_refuses_repeated_parameters_as_the_planner_does():
    with pytest.raises(ValueError, match="more than once: 'start'"):
        plan_selector_from_query(MultiDict([("start", "0"), ("goal", "19"), ("start", "5")]))
    assert plan_selector_from_query(MultiDict([("start", "0"), ("goal", "19")])) == "mopp/plan?start=0;goal=19"


@pytest.mark.parametrize("text", ["1e-300", "1e-4", "5000"])
def test_replay_rates_outside_the_range_are_refused(text):
    with pytest.raises(argparse.ArgumentTypeError, match="times real time"):
        replay_rate(text)
    assert replay_rate("0") == 0 and replay_rate("0.001") == 0.001 and replay_rate("1000") == 1000


def test_the_frame_record_takes_out_of_order_indices_without_walking_the_runs():
    import random

    from shared.runtime import FrameRecord, to_intervals

    record = FrameRecord()
    rng = random.Random(22)
    indices = [0, 10**9, 5, 10**9 - 1, 3, 4, 6] + [rng.randrange(0, 200) for _ in range(500)]
    for index in indices:  # before: each out-of-order index expanded every run into a set (10**9 here)
        record.add("s", index)
    assert record.intervals["s"] == to_intervals(sorted(set(indices)))
