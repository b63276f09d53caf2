"""Object detection on camera frames with YOLOX-Nano (COCO), in PyTorch (bf16 graph or eager fp32) or onnxruntime.

Pipeline (matches the official YOLOX export, see ``assets/PROVENANCE.md``):

1. Pre-processing: BGR, raw 0-255 floats (no mean/std). Resize by ``r = min(H / h, W / w)`` (bilinear) and
   paste at the *top-left* of an ``H x W`` canvas filled with 114. Grey frames are expanded to 3 channels.
2. Network: ``(1, N, 85)`` raw rows ``[x, y, w, h, obj, 80 class scores]`` (sigmoids already applied).
3. Decoding (Ge et al. 2021, anchor-free): for stride ``s`` in 8/16/32 and cell ``(gx, gy)`` (row-major),
   ``cx = (x + gx) * s``, ``cy = (y + gy) * s``, ``w = exp(w) * s``, ``h = exp(h) * s``; boxes are divided
   by ``r`` to return to image pixels and clipped to the image.
4. Class and score: each anchor takes its best class over *all* 80 classes (so a bus is not reported as a
   lower-scoring truck); score = objectness * class score. Anchors whose best class is not requested or whose
   score is under the threshold are dropped.
5. NMS at IoU 0.45, class-agnostic over the four vehicle classes and per class otherwise, then only the
   requested classes are kept: one vehicle gives one box even when two classes both fire on it (a pickup as
   car 0.80 and truck 0.31 must count once), and it keeps its most likely class whatever classes were
   requested. Any of the 80 COCO classes may be requested (``COCO_NAMES``), e.g. ``person``, ``stop sign``.

Default input size: 256x832 (H x W). A 1242x375 KITTI frame becomes 832x251 (r = 0.67). The form of the
network is chosen at start by a probe (``optimise="auto"``, ``probe.py``): on the 2-core AVX2 machine here
onnxruntime on the exported torch module, 1.5-1.7x faster than eager fp32 with the same boxes; on CPUs with
AMX, the bf16 oneDNN graph where it agrees. On the 30 labelled KITTI object images it finds 38 of the 43
vehicles at KITTI's moderate level, as many as 480x832 (``bench/bench_kitti_recall.py``, docs/detector.md);
416x416 finds few (small cars vanish). Cameras narrower than the input's 3.25:1 get a band of rows around
their horizon (``band.py``) through ``rows``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from services.detector.acceleration import FORM_NAMES, FastPath, Optimise, resolve_optimise
from services.detector.anchors import anchor_grid, decode_boxes  # noqa: F401 - anchor_grid: part of this API
from services.detector.defaults import DEFAULT_CLASSES, DEFAULT_SIZE
from services.detector.model import STRIDES
from services.detector.probe import (
    PROBE_CACHE,
    ProbeCache,
    ProbeResult,
    candidate_forms,
    default_builders,
    machine_key,
    probe_image,
    run_probe,
)
from services.detector.weights import DEFAULT_ONNX_PATH, build_yolox_nano

# The 80 COCO classes in the order of the model's class scores (YOLOX's COCO_CLASSES).
COCO_NAMES: tuple[str, ...] = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard",
    "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase", "scissors",
    "teddy bear", "hair drier", "toothbrush",
)
COCO_IDS: dict[str, int] = {name: i for i, name in enumerate(COCO_NAMES)}
COCO_VEHICLE_IDS: dict[str, int] = {"car": 2, "motorcycle": 3, "bus": 5, "truck": 7}
NMS_IOU = 0.45
PAD_VALUE = 114.0

Backend = Literal["torch", "onnxruntime"]


@dataclass(frozen=True)
class Detection:
    """One detected object: class name, score in [0, 1], box ``(x1, y1, x2, y2)`` in image pixels."""

    cls: str
    score: float
    box: tuple[float, float, float, float]


def validate_size(size: tuple[int, int]) -> tuple[int, int]:
    """Return ``size`` as ``(H, W)`` ints; raise ValueError unless both are positive multiples of 32."""
    if len(size) != 2:
        raise ValueError(f"size must be (height, width), got {size!r}")
    h, w = (int(v) for v in size)
    if h <= 0 or w <= 0 or h % STRIDES[-1] or w % STRIDES[-1]:
        raise ValueError(f"input size must be positive multiples of {STRIDES[-1]} (H x W), got {h}x{w}")
    return h, w


def validate_classes(classes: Sequence[str]) -> tuple[str, ...]:
    """Return ``classes`` as a tuple; raise ValueError naming the valid ones on an unknown or empty list."""
    if isinstance(classes, str):
        classes = (classes,)
    classes = tuple(classes)
    unknown = [c for c in classes if c not in COCO_IDS]
    if unknown or not classes:
        raise ValueError(
            f"unknown class(es) {unknown or '(none given)'}; valid classes (COCO): {', '.join(COCO_NAMES)}"
        )
    return classes


def validate_rows(rows: Sequence[float] | None) -> tuple[float, float] | None:
    """Return ``rows`` as ``(top, bottom)`` floats, or None; raise ValueError unless ``0 <= top < bottom <= 1``."""
    if rows is None:
        return None
    try:
        top, bottom = (float(v) for v in rows)
    except (TypeError, ValueError):
        raise ValueError(f"rows must be (top, bottom) fractions of the image height, got {rows!r}") from None
    if not 0.0 <= top < bottom <= 1.0:
        raise ValueError(f"rows must be fractions of the image height with 0 <= top < bottom <= 1, "
                         f"got {top:g}:{bottom:g}")
    return top, bottom


def row_band(height: int, rows: tuple[float, float] | None) -> tuple[int, int]:
    """The image rows ``[first, end)`` of the band ``rows`` (fractions) of an image ``height`` rows tall."""
    if rows is None:
        return 0, height
    first = min(height - 1, int(round(rows[0] * height)))
    return first, max(first + 1, int(round(rows[1] * height)))


def shift_rows(detections: list[Detection], dy: float) -> list[Detection]:
    """Detections of a band starting at image row ``dy``, in the coordinates of the whole image."""
    if not dy:
        return detections
    return [Detection(d.cls, d.score, (d.box[0], d.box[1] + dy, d.box[2], d.box[3] + dy)) for d in detections]


def as_bgr(image: np.ndarray) -> np.ndarray:
    """Return an ``(h, w, 3)`` BGR view/copy of a BGR, BGRA or grey (``(h, w)`` or ``(h, w, 1)``) image."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ValueError(f"image is empty (shape {image.shape})")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return np.repeat(image.reshape(image.shape[0], image.shape[1], 1), 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return image[:, :, :3]
    raise ValueError(f"image must be (h, w), (h, w, 1), (h, w, 3) or (h, w, 4), got shape {image.shape}")


def letterbox(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Resize keeping aspect and paste top-left on a 114-filled canvas.

    Input: ``(h, w, 3)`` image (uint8 or float, 0-255). Output: ``((3, H, W) float32 CHW, ratio r)``.
    """
    out_h, out_w = size
    h, w = image.shape[:2]
    r = min(out_h / h, out_w / w)
    new_w, new_h = max(1, int(w * r)), max(1, int(h * r))
    resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    canvas = np.full((3, out_h, out_w), PAD_VALUE, dtype=np.float32)
    canvas[:, :new_h, :new_w] = resized.transpose(2, 0, 1)
    return canvas, r


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``(4,)`` box with each row of ``(M, 4)`` boxes (xyxy)."""
    ix1 = np.maximum(box[0], boxes[:, 0])
    iy1 = np.maximum(box[1], boxes[:, 1])
    ix2 = np.minimum(box[2], boxes[:, 2])
    iy2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = NMS_IOU) -> np.ndarray:
    """Greedy non-maximum suppression; returns kept indices, highest score first."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        best = order[0]
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(boxes[best], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def postprocess(
    raw: np.ndarray,
    size: tuple[int, int],
    ratio: float,
    image_shape: tuple[int, int],
    classes: Sequence[str],
    score_threshold: float,
    nms_iou: float = NMS_IOU,
) -> list[Detection]:
    """Turn one image's raw ``(N, 85)`` network output into detections in image pixels (steps 3-5 above).

    NMS runs over all four vehicle classes *before* keeping the requested ones, so an ambiguous vehicle
    keeps the class it is most likely to be: asking for trucks only does not turn a car into a truck.
    """
    class_scores = raw[:, 5:] * raw[:, 4:5]
    best = class_scores.argmax(axis=1)
    score = class_scores[np.arange(len(best)), best]
    wanted = set(classes)
    # Vehicles always take part (a car must not come back as a lower-scoring truck), other classes if asked.
    considered = set(COCO_VEHICLE_IDS.values()) | {COCO_IDS[c] for c in wanted}
    keep = np.isin(best, list(considered)) & (score >= score_threshold)
    if not keep.any():
        return []
    boxes = decode_boxes(raw, size)[keep] / ratio
    img_h, img_w = image_shape
    boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, img_w)
    boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, img_h)
    score, best = score[keep], best[keep]
    return [
        Detection(COCO_NAMES[int(best[i])], float(score[i]), tuple(float(v) for v in boxes[i]))
        for i in grouped_nms(boxes, score, best, nms_iou)
        if COCO_NAMES[int(best[i])] in wanted
    ]


def nms_group(class_id: int) -> int:
    """NMS group of a COCO class: the vehicles share one (class-agnostic among them), others have their own.

    A person on a bicycle, or a traffic light on its pole by a stop sign, are different objects whose boxes
    overlap a lot; one pickup scored as car and as truck is one object.
    """
    return -1 if class_id in COCO_VEHICLE_IDS.values() else class_id


def grouped_nms(boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray,
                iou_threshold: float = NMS_IOU) -> np.ndarray:
    """:func:`nms` within each :func:`nms_group`; kept indices, highest score first."""
    groups = np.array([nms_group(int(c)) for c in class_ids])
    kept = [np.flatnonzero(groups == g)[nms(boxes[groups == g], scores[groups == g], iou_threshold)]
            for g in np.unique(groups)]
    order = np.concatenate(kept)
    return order[np.argsort(-scores[order], kind="stable")]


def _onnx_session(path: Path, size: tuple[int, int], threads: int | None):
    """An onnxruntime session with the export's fixed 416x416 input re-declared as ``size``."""
    import onnx

    try:
        import onnxruntime as ort
    except ImportError:
        raise RuntimeError("the onnxruntime backend needs onnxruntime: pip install -c constraints.txt "
                           "onnxruntime (or install the project with its [test] extra); the default "
                           "backend is torch") from None

    model = onnx.load(str(path))
    dims = model.graph.input[0].type.tensor_type.shape.dim
    dims[2].dim_value, dims[3].dim_value = size
    # The stored intermediate shapes are for 416x416; drop them so onnxruntime infers new ones.
    del model.graph.value_info[:]
    for out in model.graph.output:
        out.type.tensor_type.shape.dim[1].dim_param = "anchors"
    options = ort.SessionOptions()
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


class Detector:
    """YOLOX-Nano vehicle detector.

    ``size``: network input ``(H, W)``, multiples of 32. ``classes``: COCO class names (``COCO_NAMES``).
    ``threads``: if given, ``torch.set_num_threads(threads)`` (process-wide) or onnxruntime's intra-op
    threads. ``backend``: ``"torch"`` (our native module, default) or ``"onnxruntime"`` (the shipped file).
    ``model_path``: the ONNX export to take weights from (default: the shipped asset). ``optimise``
    (torch, see ``acceleration.py``): ``"auto"`` (default: the fastest form agreeing with eager fp32 on this
    machine, by a start-up probe cached in ``probe_cache``, ``probe.py``; None: probe every time, cache
    nothing), ``"eager"`` (fp32), ``"channels-first"``, ``"onednn"`` (oneDNN Graph fp32), ``"onnxruntime"``
    (the module exported at start), ``"bf16"`` (oneDNN-fused bf16 graph, CPUs with AMX or AVX512-BF16) or
    ``"compile"`` (inductor, fp32, same outputs to 1e-4, built in a background thread while eager fp32
    answers). :attr:`optimise` holds the form chosen, :attr:`fast` the :class:`FastPath` (None for eager),
    :attr:`probe` the probe's result (``"auto"`` only).

    ``rows``: ``None`` (default: the whole image) or ``(top, bottom)``, fractions of the image height
    (``0 <= top < bottom <= 1``): only that band goes to the network, and the boxes come back in the whole
    image's coordinates. For cameras narrower than the input's aspect (3.25:1 at 256x832), where the input is
    height-limited: dropping the sky rows enlarges the road. On 16:9 crops of KITTI frames, 256x832 finds 83
    vehicles on the whole image, 480x832 110, and 256x832 on rows 0.2-0.32:1 90-112 (112 at 0.27:1; the count
    swings with the exact top row) in half the time of 480x832 (``bench/bench_wide_crop.py``,
    docs/detector.md). The project's KITTI-shaped 3.3:1 frames gain
    nothing: there the input is width-limited, so a band is shrunk exactly as much as the whole frame. Boxes cut
    by the band's top are cut as by the image's top (:class:`~services.detector.counting.GroundPlane`
    ``first_row``).
    """

    def __init__(
        self,
        size: tuple[int, int] = DEFAULT_SIZE,
        score_threshold: float = 0.3,
        classes: Sequence[str] = DEFAULT_CLASSES,
        device: str = "cpu",
        threads: int | None = None,
        backend: Backend = "torch",
        model_path: str | Path = DEFAULT_ONNX_PATH,
        nms_iou: float = NMS_IOU,
        optimise: Optimise = "auto",
        rows: Sequence[float] | None = None,
        probe_cache: str | Path | None = PROBE_CACHE,
    ):
        self.size = validate_size(size)
        self.rows = validate_rows(rows)
        self.classes = validate_classes(classes)
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold must be in [0, 1], got {score_threshold}")
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1 or None, got {threads}")
        if backend not in ("torch", "onnxruntime"):
            raise ValueError(f"backend must be 'torch' or 'onnxruntime', got {backend!r}")
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.backend = backend
        self.device = torch.device(device)
        self.optimise = resolve_optimise(optimise, self.device) if backend == "torch" else "eager"
        self.fast: FastPath | None = None
        self.probe: ProbeResult | None = None  # the start-up probe of optimise="auto" (probe.py)
        self.probe_problem = ""  # why the probe cache could not be used, for the log
        if backend == "torch":
            if threads is not None:
                torch.set_num_threads(threads)
            # channels_last is ~10 % faster for this depthwise network on CPU (measured, same outputs); so is
            # the Focus stem as one strided convolution (same outputs to 1e-5, no strided copies + concat).
            model = build_yolox_nano(model_path)
            model.backbone.stem = model.backbone.stem.as_strided_conv()
            self._model = model.to(self.device, memory_format=torch.channels_last)
            if self.optimise == "auto":
                self._choose_form(Path(model_path), probe_cache)
            elif self.optimise != "eager":
                example = torch.full((1, 3, *self.size), PAD_VALUE, device=self.device)
                # bf16 builds in about a second, at once (the same form for every frame); inductor takes
                # minutes, in a background thread while eager answers.
                self.fast = FastPath(self._model, example.contiguous(memory_format=torch.channels_last),
                                     self.optimise, background=self.optimise == "compile")
        else:
            if self.device.type != "cpu":
                raise ValueError(f"the onnxruntime backend runs on cpu only, got device {device!r}")
            self._session = _onnx_session(Path(model_path), self.size, threads)

    def _choose_form(self, model_path: Path, probe_cache: str | Path | None) -> None:
        """``optimise="auto"``: the form the probe finds fastest among those agreeing with eager fp32, from the
        cache when this machine was probed before (then only the winner is built)."""
        forms = candidate_forms(self.device)
        self.optimise = "eager"
        if forms == ["eager"]:
            return
        example = torch.from_numpy(probe_image(self.size))[None].to(self.device)
        example = example.contiguous(memory_format=torch.channels_last)
        key = machine_key(self.size, torch.get_num_threads(), model_path)
        cache = None if probe_cache is None else ProbeCache(Path(probe_cache))
        self.probe = None if cache is None else cache.get(key)
        if self.probe is not None:
            self.optimise = self.probe.chosen
            if self.optimise != "eager":
                self.fast = FastPath(self._model, example, self.optimise, background=False)
        else:
            self.probe, built = run_probe(self._model, default_builders(self._model, example, forms), example,
                                          self.size, key)
            self.optimise = self.probe.chosen
            if self.optimise != "eager":
                self.fast = FastPath.ready_made(self._model, self.optimise, built[self.optimise])
            if cache is not None:
                cache.put(self.probe)
        self.probe_problem = "" if cache is None else cache.problem

    def raw_outputs(self, batch: np.ndarray) -> np.ndarray:
        """Run the network on a ``(B, 3, H, W)`` float32 batch; returns ``(B, N, 85)`` numpy."""
        if self.backend == "torch":
            with torch.inference_mode():
                x = torch.from_numpy(batch).to(self.device).contiguous(memory_format=torch.channels_last)
                if self.fast is None:
                    return self._model(x).cpu().numpy()
                # The built forms are specialised to batch 1: image by image, so a batch equals single calls.
                return np.concatenate([self.fast(x[i:i + 1]).cpu().numpy() for i in range(len(x))])
        # The export fixes batch 1 in its Reshape nodes, so run image by image.
        return np.concatenate([self._session.run(None, {"images": img[None]})[0] for img in batch])

    def describe(self) -> str:
        """What runs the network, for logs: backend, form, and whether a faster form is still being built."""
        if self.backend != "torch":
            return f"{self.backend}, {self.size[0]}x{self.size[1]}{self._rows_text()}"
        state = "" if self.fast is None else (" (eager fp32 until built)" if not self.fast.ready.is_set() else
                                               "" if self.fast.built is not None else
                                               f" (build failed, eager fp32: {self.fast.error})")
        probe = "" if self.probe is None else f"; {self.probe.summary()}"
        return f"torch {FORM_NAMES[self.optimise]}{state}, {self.size[0]}x{self.size[1]}{self._rows_text()}{probe}"

    def _rows_text(self) -> str:
        return "" if self.rows is None else f", rows {self.rows[0]:g}:{self.rows[1]:g} of the image"

    def detect(self, image: np.ndarray) -> list[Detection]:
        """Detections for one BGR or grey image (uint8 or float 0-255), highest score first."""
        return self.detect_batch([image])[0]

    def detect_batch(self, images: Sequence[np.ndarray]) -> list[list[Detection]]:
        """Detections for several images (any sizes) in one network call; one list per image."""
        if len(images) == 0:
            return []
        bgr = [as_bgr(img) for img in images]
        bands = [row_band(img.shape[0], self.rows) for img in bgr]
        bgr = [img[first:end] for img, (first, end) in zip(bgr, bands)]
        prepared = [letterbox(img, self.size) for img in bgr]
        raw = self.raw_outputs(np.stack([canvas for canvas, _ in prepared]))
        return [
            shift_rows(postprocess(raw[i], self.size, r, img.shape[:2], self.classes, self.score_threshold,
                                   self.nms_iou), first)
            for i, ((_, r), img, (first, _)) in enumerate(zip(prepared, bgr, bands))
        ]
