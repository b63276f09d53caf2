"""The detector on labelled KITTI object frames, ../shared/data/detector/kitti_object (skipped if absent)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.detector.detect import Detection, Detector, box_iou
from tests.conftest import require_shared

REPO_ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)  # the machine is shared


def kitti_object_dir() -> Path:
    """../shared/data/detector/kitti_object (or under $MOPP_SHARED); skips the test when it is absent."""
    return require_shared("data", "detector", "kitti_object")


def read_labels(path: Path) -> list[tuple[str, np.ndarray]]:
    """KITTI object labels: ``type trunc occl alpha left top right bottom ...`` -> ``[(type, xyxy box)]``."""
    labels = []
    for line in path.read_text().splitlines():
        fields = line.split()
        if fields:
            labels.append((fields[0], np.array([float(v) for v in fields[4:8]])))
    return labels


def frame(name: str) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    root = kitti_object_dir()
    image = cv2.imread(str(root / "image_2" / f"{name}.png"))
    assert image is not None, f"cannot read {name}.png"
    return image, read_labels(root / "label_2" / f"{name}.txt")


def best_match(detections: list[Detection], box: np.ndarray) -> tuple[Detection | None, float]:
    if not detections:
        return None, 0.0
    ious = box_iou(box, np.array([d.box for d in detections]))
    return detections[int(ious.argmax())], float(ious.max())


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector(threads=1)  # the default size and threshold


@pytest.mark.parametrize("name", ["000001", "000002"])
def test_labelled_cars_are_found_at_the_default_size(detector, name):
    image, labels = frame(name)
    cars = [box for kind, box in labels if kind == "Car"]
    assert cars, f"{name} should have a labelled Car"
    detections = detector.detect(image)
    for box in cars:
        match, iou = best_match(detections, box)
        assert match is not None and iou >= 0.5, f"Car {box} of {name}: best IoU {iou:.2f}"
        assert match.cls == "car"


def test_the_far_truck_of_000001_is_found_with_a_larger_input():
    # Known limit, measured: at the default 256x832 this 30x33 px truck (69 m away) scores 0.13, under the
    # threshold; the COCO model sees a bus in it (it is a box truck from behind). At 320x1024 it is found.
    image, labels = frame("000001")
    (truck,) = [box for kind, box in labels if kind == "Truck"]
    detections = Detector(size=(320, 1024), classes=("car", "truck", "bus"), threads=1).detect(image)
    match, iou = best_match(detections, truck)
    assert match is not None and iou >= 0.5, f"best IoU {iou:.2f}"
    assert match.cls in ("truck", "bus")
    car = next(box for kind, box in labels if kind == "Car")
    assert best_match(detections, car)[1] >= 0.5


def test_no_vehicle_on_the_pedestrian(detector):
    image, labels = frame("000000")
    (person,) = [box for kind, box in labels if kind == "Pedestrian"]
    assert best_match(detector.detect(image), person)[1] < 0.3


def test_grey_frames_still_find_the_car(detector):
    image, labels = frame("000002")
    car = next(box for kind, box in labels if kind == "Car")
    match, iou = best_match(detector.detect(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)), car)
    assert iou >= 0.5 and match.cls == "car"


def test_torch_fp32_and_onnxruntime_backends_agree():
    image, _ = frame("000002")
    ours = Detector(threads=1, optimise="eager").detect(image)  # the same arithmetic (bf16: test_detector_model)
    reference = Detector(threads=1, backend="onnxruntime").detect(image)
    assert len(ours) == len(reference) >= 2
    for a, b in zip(ours, reference):
        assert a.cls == b.cls and a.score == pytest.approx(b.score, abs=1e-3)
        assert np.allclose(a.box, b.box, atol=0.5)


def test_batch_equals_one_by_one(detector):
    images = [frame("000001")[0], frame("000002")[0]]
    batch = detector.detect_batch(images)
    for image, dets in zip(images, batch):
        single = detector.detect(image)
        assert [d.cls for d in dets] == [d.cls for d in single] and len(single) >= 1
        assert np.allclose([d.box for d in dets], [d.box for d in single], atol=1e-2)
