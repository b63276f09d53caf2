"""Load the YOLOX-Nano weights from the shipped ONNX export into our native module (``model.py``).

The official export folds batch norm into each convolution and names only the 18 head convolutions, so the
mapping is by *order*: the i-th Conv node of the ONNX graph (in graph order, which is execution order) goes to
the i-th ``nn.Conv2d`` of the module (in registration order). Every tensor is shape-checked, and stride and
groups are compared as well, so a module that does not match the export fails loudly with
:class:`WeightMappingError` instead of silently producing garbage.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from services.detector.model import YOLOXNano

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
DEFAULT_ONNX_PATH = ASSETS_DIR / "yolox_nano_coco.onnx"


class WeightMappingError(ValueError):
    """The ONNX convolutions do not line up with the module's convolutions (count, shape, stride, groups)."""


@dataclass(frozen=True)
class OnnxConv:
    """One Conv node of an ONNX graph: its weight and bias arrays and the attributes we check."""

    node_name: str
    weight: np.ndarray
    bias: np.ndarray | None
    stride: tuple[int, int]
    groups: int


def read_onnx_convs(path: str | Path = DEFAULT_ONNX_PATH) -> list[OnnxConv]:
    """Read every Conv node's initializers from the ONNX file at ``path``, in graph order.

    Raises ``FileNotFoundError`` if the file is missing and :class:`WeightMappingError` if a Conv takes its
    weight from something that is not an initializer (then the file is not a plain export).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model not found: {path}")
    return list(_read_onnx_convs_cached(str(path.resolve()), path.stat().st_mtime_ns))


@functools.lru_cache(maxsize=4)
def _read_onnx_convs_cached(resolved_path: str, _mtime_ns: int) -> tuple[OnnxConv, ...]:
    # The mtime is part of the key so that a rewritten file is read again.
    graph = onnx.load(resolved_path).graph
    initializers = {init.name: init for init in graph.initializer}
    convs = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.input[1] not in initializers:
            raise WeightMappingError(f"{node.name}: weight {node.input[1]!r} is not an initializer")
        weight = numpy_helper.to_array(initializers[node.input[1]])
        bias = None
        if len(node.input) > 2 and node.input[2]:
            if node.input[2] not in initializers:
                raise WeightMappingError(f"{node.name}: bias {node.input[2]!r} is not an initializer")
            bias = numpy_helper.to_array(initializers[node.input[2]])
        stride = tuple(int(s) for s in attrs.get("strides", (1, 1)))
        convs.append(OnnxConv(node.name, weight, bias, stride, int(attrs.get("group", 1))))
    return tuple(convs)


def module_convs(model: nn.Module) -> list[tuple[str, nn.Conv2d]]:
    """The module's convolutions as ``(qualified name, conv)`` in registration order."""
    return [(name, m) for name, m in model.named_modules() if isinstance(m, nn.Conv2d)]


def _check_tensor(
    layer: str, what: str, expected: tuple[int, ...], got: tuple[int, ...], source: str
) -> None:
    if expected != got:
        raise WeightMappingError(
            f"{layer}.{what}: module expects shape {expected}, ONNX {source} has shape {got}"
        )


def conv_state_dict(model: nn.Module, convs: list[OnnxConv]) -> dict[str, torch.Tensor]:
    """Map ONNX convolutions onto ``model``'s convolutions by order, checking every tensor.

    Returns a state dict (``{"<layer>.weight": tensor, "<layer>.bias": tensor, ...}``) covering all convs.
    Raises :class:`WeightMappingError` naming the layer and both shapes on the first mismatch, or when the
    number of convolutions differs.
    """
    targets = module_convs(model)
    if len(targets) != len(convs):
        raise WeightMappingError(f"module has {len(targets)} convolutions, ONNX graph has {len(convs)}")
    state: dict[str, torch.Tensor] = {}
    for (name, conv), src in zip(targets, convs):
        _check_tensor(name, "weight", tuple(conv.weight.shape), tuple(src.weight.shape), src.node_name)
        if conv.bias is None or src.bias is None:
            raise WeightMappingError(
                f"{name}: bias presence differs (module: {conv.bias is not None}, "
                f"ONNX {src.node_name}: {src.bias is not None}); expected folded batch norm on both"
            )
        _check_tensor(name, "bias", tuple(conv.bias.shape), tuple(src.bias.shape), src.node_name)
        if tuple(conv.stride) != src.stride or conv.groups != src.groups:
            raise WeightMappingError(
                f"{name}: module has stride {tuple(conv.stride)} groups {conv.groups}, "
                f"ONNX {src.node_name} has stride {src.stride} groups {src.groups}"
            )
        state[f"{name}.weight"] = torch.from_numpy(src.weight.copy())
        state[f"{name}.bias"] = torch.from_numpy(src.bias.copy())
    return state


def load_onnx_weights(model: nn.Module, path: str | Path = DEFAULT_ONNX_PATH) -> nn.Module:
    """Load the ONNX file's conv weights into ``model`` in place (strict: every parameter set); returns it."""
    state = conv_state_dict(model, read_onnx_convs(path))
    model.load_state_dict(state, strict=True)
    return model


def build_yolox_nano(path: str | Path = DEFAULT_ONNX_PATH) -> YOLOXNano:
    """A :class:`YOLOXNano` in eval mode, weights from the ONNX export at ``path`` (default: shipped)."""
    model = YOLOXNano()
    load_onnx_weights(model, path)
    return model.eval()
