"""Our native YOLOX-Nano against onnxruntime running the shipped export, and the weight mapping's checks."""

from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from services.detector import acceleration
from services.detector.detect import Detector, box_iou, grouped_nms, letterbox, row_band
from services.detector.model import YOLOXNano, num_anchors
from services.detector.weights import (
    DEFAULT_ONNX_PATH,
    WeightMappingError,
    build_yolox_nano,
    conv_state_dict,
    load_onnx_weights,
    read_onnx_convs,
)
from tests.conftest import require_shared

REPO_ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)  # the machine is shared


def shared_path(*parts: str) -> Path:
    """A path inside ../shared (or $MOPP_SHARED); skips the test when it is absent."""
    return require_shared(*parts)


@pytest.fixture(scope="module")
def model() -> YOLOXNano:
    return build_yolox_nano()


def onnx_session(size: tuple[int, int]) -> ort.InferenceSession:
    """onnxruntime on the shipped file, its declared 416x416 input relaxed to ``size``."""
    proto = onnx.load(str(DEFAULT_ONNX_PATH))
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    dims[2].dim_value, dims[3].dim_value = size
    del proto.graph.value_info[:]
    proto.graph.output[0].type.tensor_type.shape.dim[1].dim_param = "anchors"
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])


def assert_matches_onnxruntime(model: YOLOXNano, batch: np.ndarray) -> None:
    reference = onnx_session(batch.shape[2:]).run(None, {"images": batch})[0]
    with torch.inference_mode():
        ours = model(torch.from_numpy(batch)).numpy()
    assert ours.shape == reference.shape == (1, num_anchors(*batch.shape[2:]), 85)
    scale = max(1.0, float(np.abs(reference).max()))
    assert np.abs(ours - reference).max() < 1e-3 * scale
    # Objectness and class scores are sigmoids, as in the export.
    assert ours[..., 4:].min() >= 0.0 and ours[..., 4:].max() <= 1.0


@pytest.mark.parametrize("size", [(416, 416), (256, 832)])
def test_raw_output_matches_onnxruntime_on_random_input(model, size):
    batch = np.random.default_rng(7).uniform(0, 255, (1, 3, *size)).astype(np.float32)
    assert_matches_onnxruntime(model, batch)


def test_raw_output_matches_onnxruntime_on_a_real_frame(model):
    image = cv2.imread(str(shared_path("data", "detector", "kitti_object", "image_2", "000002.png")))
    canvas, _ = letterbox(image, (256, 832))
    assert_matches_onnxruntime(model, canvas[None])


def test_batches_are_independent(model):
    rng = np.random.default_rng(3)
    batch = rng.uniform(0, 255, (2, 3, 64, 96)).astype(np.float32)
    with torch.inference_mode():
        together = model(torch.from_numpy(batch)).numpy()
        alone = model(torch.from_numpy(batch[1:])).numpy()
    assert np.abs(together[1:] - alone).max() < 1e-4


def test_input_not_a_multiple_of_32_is_rejected(model):
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.zeros(1, 3, 100, 128))


def test_a_wrong_weight_shape_raises_weight_mapping_error_naming_layer_and_shapes():
    convs = read_onnx_convs()
    bad = list(convs)
    bad[5] = dataclasses.replace(convs[5], weight=np.zeros((16, 8, 1, 1), np.float32))
    with pytest.raises(WeightMappingError) as info:
        conv_state_dict(YOLOXNano(), bad)
    message = str(info.value)
    assert "backbone.dark2.1.m.0.conv1.conv.weight" in message
    assert "(16, 16, 1, 1)" in message and "(16, 8, 1, 1)" in message


def test_a_corrupted_onnx_file_is_refused(tmp_path):
    proto = onnx.load(str(DEFAULT_ONNX_PATH))
    bias_name = next(n.input[2] for n in proto.graph.node if n.op_type == "Conv")
    for i, init in enumerate(proto.graph.initializer):
        if init.name == bias_name:  # the first conv's bias, 16 values -> 15
            array = numpy_helper.to_array(init)[:15]
            proto.graph.initializer[i].CopyFrom(numpy_helper.from_array(array, bias_name))
    path = tmp_path / "corrupted.onnx"
    onnx.save(proto, str(path))
    with pytest.raises(WeightMappingError, match=r"backbone\.stem\.conv\.conv\.bias.*\(16,\).*\(15,\)"):
        load_onnx_weights(YOLOXNano(), path)


def test_a_missing_convolution_is_refused():
    with pytest.raises(WeightMappingError, match="113"):
        conv_state_dict(YOLOXNano(), read_onnx_convs()[:-1])


def test_detector_rejects_bad_arguments():
    with pytest.raises(ValueError, match="valid classes .COCO.: person, bicycle, car"):
        Detector(classes=("car", "plane"))
    with pytest.raises(ValueError, match="multiples of 32"):
        Detector(size=(250, 832))
    with pytest.raises(ValueError, match="backend"):
        Detector(backend="tensorrt")


def test_image_shapes_accepted_and_refused():
    detector = Detector(threads=1)
    grey = np.full((120, 300), 128, np.uint8)
    for image in (grey, grey[:, :, None], np.repeat(grey[:, :, None], 4, axis=2)):
        assert detector.detect(image) == []  # a flat grey frame holds no vehicle
    with pytest.raises(ValueError, match="shape"):
        detector.detect(np.zeros((10, 10, 2), np.uint8))
    with pytest.raises(ValueError, match="empty"):
        detector.detect(np.zeros((0, 10, 3), np.uint8))
    with pytest.raises(TypeError, match="numpy array"):
        detector.detect([[0, 1], [2, 3]])


def test_a_form_built_in_the_background_answers_eager_until_ready_then_its_own_outputs(monkeypatch):
    # What Detector(optimise="compile") relies on (FastPath, background=True), with a form that builds in a
    # second: the inductor build itself takes minutes on a fresh machine and is the long job below. The real
    # channels-first builder runs; the test only holds it back until it has seen eager answer meanwhile.
    model = build_yolox_nano()
    model.backbone.stem = model.backbone.stem.as_strided_conv()
    model = model.to(memory_format=torch.channels_last).eval()
    x = torch.from_numpy(letterbox(np.full((370, 1224, 3), 90, np.uint8), (256, 832))[0])[None]
    x = x.contiguous(memory_format=torch.channels_last)
    release = threading.Event()

    def held_back(module, example):
        assert release.wait(60), "the test never released the build"
        return acceleration.build_channels_first(module, example)

    monkeypatch.setitem(acceleration.BUILDERS, "channels-first", held_back)
    with torch.inference_mode():
        fast = acceleration.FastPath(model, x, "channels-first", background=True)
        before, eager = fast(x), model(x)
        assert not fast.ready.is_set() and fast.built is None
        assert torch.equal(before, eager)  # eager itself answered while the build ran
        release.set()
        assert fast.wait(timeout=60), f"build failed: {fast.error}"
        after = fast(x)
    assert fast.built is not None
    assert torch.allclose(after, eager, atol=1e-3)
    with pytest.raises(ValueError, match="optimise"):  # (also in the long job below)
        Detector(optimise="tensorrt")


LONG_JOBS = "MOPP_LONG_JOBS"


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get(LONG_JOBS) != "1",
                    reason=f"a long job: inductor's first C++ build takes 2-6 min on a fresh 2-core machine "
                           f"({LONG_JOBS}"
                           "=1 runs it; bench/bench_detector_forms.py --with-compile measures the form)")
def test_compiled_detector_runs_eager_until_ready_then_gives_the_same_boxes(monkeypatch):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(Path.home() / ".cache" / "mopp" / "inductor"))
    image = cv2.imread(str(shared_path("data", "detector", "kitti_object", "image_2", "000001.png")))
    eager = Detector(threads=1, optimise="eager")
    compiled = Detector(threads=1, optimise="compile")
    before = compiled.detect(image)  # answered by eager while the compile runs in its thread
    assert compiled.fast.wait(timeout=900), f"compile failed: {compiled.fast.error}"
    after, reference = compiled.detect(image), eager.detect(image)
    assert [d.cls for d in after] == [d.cls for d in reference] == [d.cls for d in before]
    for ours, theirs in zip(after, reference):
        assert ours.score == pytest.approx(theirs.score, abs=1e-3)
        assert np.allclose(ours.box, theirs.box, atol=0.05)
    with pytest.raises(ValueError, match="optimise"):
        Detector(optimise="tensorrt")


def kitti_colour_frames() -> list[np.ndarray]:
    root = shared_path("data", "detector")
    paths = sorted((root / "kitti_object" / "image_2").glob("*.png")) + sorted((root / "kitti06_color").glob("*.png"))
    return [cv2.imread(str(p)) for p in paths]


@pytest.mark.skipif(not acceleration.native_bf16(), reason="this CPU has no hardware bf16 (AMX or AVX512-BF16)")
def test_bf16_is_probed_here_and_finds_the_boxes_fp32_finds(tmp_path):
    auto = Detector(threads=1, probe_cache=tmp_path / "probe.json")
    assert "bf16" in [t.form for t in auto.probe.trials], auto.describe()  # whether it wins is the probe's call
    fp32 = Detector(threads=1, optimise="eager")
    bf16 = Detector(threads=1, optimise="bf16")
    assert bf16.optimise == "bf16" and bf16.fast.built is not None, bf16.describe()
    assert bf16.describe().startswith("torch bf16")
    found = total = 0
    for image in kitti_colour_frames():
        ours = bf16.detect(image)
        for ref in fp32.detect(image):
            total += 1
            same = [d for d in ours if d.cls == ref.cls]
            if same:
                ious = box_iou(np.array(ref.box), np.array([d.box for d in same]))
                best = same[int(ious.argmax())]
                # bf16 moves a box by a pixel or two and a score by a few hundredths, not more.
                found += int(ious.max() >= 0.9 and abs(best.score - ref.score) < 0.05)
    assert total >= 15 and found >= total - 1, f"{found} of {total} fp32 boxes kept by bf16"


def test_without_hardware_bf16_auto_never_probes_it_and_asking_for_bf16_says_why(monkeypatch):
    monkeypatch.setattr(acceleration, "native_bf16", lambda: False)
    detector = Detector(threads=1, probe_cache=None)
    probed = {t.form for t in detector.probe.trials}
    assert "bf16" not in probed and {"eager", "onednn", "onnxruntime"} <= probed
    assert detector.optimise in probed and detector.describe().startswith("torch ")
    assert detector.detect(np.full((120, 300), 128, np.uint8)) == []
    eager = Detector(threads=1, optimise="eager")
    assert eager.optimise == "eager" and eager.fast is None and eager.describe() == "torch eager fp32, 256x832"
    with pytest.raises(ValueError, match="AMX or AVX512-BF16"):
        Detector(optimise="bf16")


def test_a_failed_bf16_build_leaves_eager_fp32_and_says_why(monkeypatch):
    def broken(module, example):
        raise RuntimeError("no oneDNN graph here")

    monkeypatch.setattr(acceleration, "native_bf16", lambda: True)
    monkeypatch.setitem(acceleration.BUILDERS, "bf16", broken)
    detector = Detector(threads=1, optimise="bf16")
    assert not detector.fast.wait(timeout=0) and "no oneDNN graph here" in str(detector.fast.error)
    assert "build failed, eager fp32: no oneDNN graph here" in detector.describe()
    image = np.random.default_rng(3).uniform(0, 255, (256, 832, 3)).astype(np.float32)
    batch = np.stack([letterbox(image, (256, 832))[0]])
    reference = Detector(threads=1, optimise="eager").raw_outputs(batch)
    assert np.array_equal(detector.raw_outputs(batch), reference)


def test_any_coco_class_can_be_asked_for_a_person_on_a_real_kitti_frame():
    root = shared_path("data", "detector", "kitti_object")
    label = (root / "label_2" / "000000.txt").read_text().split()
    assert label[0] == "Pedestrian"
    truth = np.array([float(v) for v in label[4:8]])
    image = cv2.imread(str(root / "image_2" / "000000.png"))
    detections = Detector(threads=1, classes=("person", "stop sign")).detect(image)
    people = [d for d in detections if d.cls == "person"]
    assert len(people) == 1 and box_iou(truth, np.array([people[0].box]))[0] >= 0.7


def test_nms_is_class_agnostic_among_vehicles_only():
    boxes = np.array([[0, 0, 10, 20], [1, 0, 11, 20], [0, 0, 10, 20]], dtype=float)
    scores = np.array([0.9, 0.5, 0.8])
    person_on_bicycle = grouped_nms(boxes[[0, 2]], scores[[0, 2]], np.array([0, 1]))  # person, bicycle
    assert sorted(person_on_bicycle.tolist()) == [0, 1]
    pickup = grouped_nms(boxes[:2], scores[:2], np.array([2, 7]))  # car and truck on one vehicle
    assert pickup.tolist() == [0]


def test_rows_must_be_fractions_top_under_bottom():
    for rows in ((0.8, 0.2), (0.5, 0.5), (-0.1, 1.0), (0.0, 1.2), (0.5,), ("x", 1.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="rows must be"):
            Detector(rows=rows)
    assert row_band(375, (0.27, 1.0)) == (101, 375) and row_band(375, None) == (0, 375)


def test_a_row_band_gives_boxes_in_whole_image_pixels_that_agree_with_the_whole_image():
    """KITTI frames are width-limited at 256x832, so the band is shrunk as much as the whole frame: the same
    vehicles must come back in the same place (the band shifts the anchor grid, so not to the pixel)."""
    root = shared_path("data", "detector")
    whole, band = Detector(threads=1), Detector(rows=(0.27, 1.0), threads=1)
    assert "256x832, rows 0.27:1 of the image" in band.describe()
    matched = 0
    for path in (root / "kitti_object" / "image_2" / "000002.png", root / "kitti06_color" / "kitti06-17-color.png"):
        image = cv2.imread(str(path))
        top = row_band(image.shape[0], band.rows)[0]
        found = band.detect(image)
        assert found, path
        # Exactly the detections of the band cut by hand, moved down by the band's first row.
        by_hand = whole.detect(image[top:])
        assert [d.box for d in found] == [(d.box[0], d.box[1] + top, d.box[2], d.box[3] + top) for d in by_hand]
        assert all(d.box[1] >= top for d in found)
        boxes = np.array([d.box for d in found])
        for d in whole.detect(image):  # every vehicle of the whole image lies below the band's top here
            assert d.box[1] > top
            best = int(np.argmax(box_iou(np.array(d.box), boxes)))
            assert box_iou(np.array(d.box), boxes)[best] >= 0.75 and found[best].cls == d.cls, (path, d)
            matched += 1
    assert matched >= 5
