"""YOLOX-Nano as a native PyTorch module, with batch norm already folded into the convolutions.

Architecture after Ge et al., "YOLOX: Exceeding YOLO Series in 2021" (arXiv:2107.08430), Nano variant
(depth multiplier 0.33, width multiplier 0.25, depthwise separable convolutions, SiLU):

- backbone: Focus stem (space-to-depth + 3x3 conv) and a depthwise CSPDarknet with four stages; the last one
  has an SPP block (max-pools 5/9/13) before its CSP layer. It yields features at strides 8, 16 and 32.
- neck: PAFPN (top-down path with nearest x2 upsampling, then bottom-up path with stride-2 convolutions).
- head: one decoupled head per stride (stem 1x1, two depthwise convs for classes, two for box + objectness).

Each convolution carries a bias because batch norm was folded into it by the ONNX export we load weights from
(see ``weights.py``). Submodules are *registered in the order the ONNX graph executes its convolutions*, so
``[m for m in model.modules() if isinstance(m, nn.Conv2d)]`` lines up one-to-one with the ONNX Conv nodes.

The output equals the ONNX export's raw tensor: ``(B, N, 5 + num_classes)`` with, per anchor,
``[x, y, w, h]`` raw regression (not decoded: no grid offset, stride or exp), then objectness and class
scores *after* a sigmoid. ``N = sum((H/s) * (W/s) for s in (8, 16, 32))`` with anchors row-major per stride.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

STRIDES: tuple[int, int, int] = (8, 16, 32)
NANO_DEPTH = 0.33
NANO_WIDTH = 0.25
COCO_NUM_CLASSES = 80


class ConvAct(nn.Module):
    """Convolution with bias (batch norm folded in), optionally followed by SiLU."""

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1, act: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride, padding=(kernel - 1) // 2, groups=groups, bias=True)
        # In place: the conv output is a fresh tensor, and skipping an allocation is measurably faster.
        self.act = nn.SiLU(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(x))


class DepthwiseSeparable(nn.Module):
    """Depthwise k x k convolution (one filter per channel) then pointwise 1x1, each with SiLU."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1):
        super().__init__()
        self.dconv = ConvAct(cin, cin, kernel, stride, groups=cin)
        self.pconv = ConvAct(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pconv(self.dconv(x))


class Bottleneck(nn.Module):
    """1x1 conv then depthwise-separable 3x3, with a residual add when ``shortcut`` and shapes allow."""

    def __init__(self, cin: int, cout: int, shortcut: bool):
        super().__init__()
        self.conv1 = ConvAct(cin, cout, 1)
        self.conv2 = DepthwiseSeparable(cout, cout, 3)
        self.use_add = shortcut and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(self.conv1(x))
        return y + x if self.use_add else y


class CSPLayer(nn.Module):
    """Cross Stage Partial layer: two 1x1 branches, ``n`` bottlenecks on the first, concat, 1x1 fuse."""

    def __init__(self, cin: int, cout: int, n: int, shortcut: bool = True):
        super().__init__()
        hidden = int(cout * 0.5)
        # Registration order = ONNX execution order: conv1, conv2, bottlenecks, conv3.
        self.conv1 = ConvAct(cin, hidden, 1)
        self.conv2 = ConvAct(cin, hidden, 1)
        self.m = nn.Sequential(*[Bottleneck(hidden, hidden, shortcut) for _ in range(n)])
        self.conv3 = ConvAct(2 * hidden, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv3(torch.cat((self.m(self.conv1(x)), self.conv2(x)), dim=1))


# (row, column) offset in the 2x2 pixel block of each Focus channel group, in the export's order.
FOCUS_BLOCKS: tuple[tuple[int, int], ...] = ((0, 0), (1, 0), (0, 1), (1, 1))


class Focus(nn.Module):
    """Space-to-depth (2x2 pixel blocks -> 4x channels, half resolution) followed by a 3x3 convolution."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv = ConvAct(4 * cin, cout, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Order as in the export: top-left, bottom-left, top-right, bottom-right.
        top_left = x[..., ::2, ::2]
        top_right = x[..., ::2, 1::2]
        bottom_left = x[..., 1::2, ::2]
        bottom_right = x[..., 1::2, 1::2]
        return self.conv(torch.cat((top_left, bottom_left, top_right, bottom_right), dim=1))

    def as_strided_conv(self) -> ConvAct:
        """The same layer as one 6x6 stride-2 convolution (padding 2) on the full-resolution image.

        Space-to-depth then a 3x3 convolution reads, for output cell ``(i, j)``, input rows ``2i - 2 .. 2i + 3``
        and the same columns: tap ``(di, dj)`` of pixel block ``(a, b)`` (row, column offset in the 2x2 block)
        is tap ``(2 di + a, 2 dj + b)`` of a 6x6 kernel, and the zero padding of the half-resolution grid is
        two zero rows/columns of the full one. YOLOv5 v6 made the same replacement (Jocher et al., 2022).
        Outputs equal the Focus ones to float rounding; it skips the four strided copies and the concat,
        which cost more than the convolution itself in bf16.
        """
        conv = self.conv.conv
        cin = conv.in_channels // 4
        weight = torch.zeros(conv.out_channels, cin, 6, 6, dtype=conv.weight.dtype)
        for block, (a, b) in enumerate(FOCUS_BLOCKS):
            channels = conv.weight.detach()[:, block * cin:(block + 1) * cin]
            weight[:, :, a::2, b::2] = channels  # (di, dj) -> (2 di + a, 2 dj + b)
        strided = ConvAct(cin, conv.out_channels, 6, stride=2, act=isinstance(self.conv.act, nn.SiLU))
        with torch.no_grad():
            strided.conv.weight.copy_(weight)
            strided.conv.bias.copy_(conv.bias.detach())
        return strided.to(conv.weight.device)


class SPPBottleneck(nn.Module):
    """Spatial pyramid pooling: 1x1 reduce, concat with stride-1 max-pools of sizes 5/9/13, 1x1 fuse.

    The pools are computed as a cascade (as in YOLOv5's SPPF): a stride-1 max-pool of size ``k2`` equals a
    pool of size ``k2 - k1 + 1`` applied to the size-``k1`` pool's output (windows compose, padding is
    -inf), so 5/9/13 become three 5x5 pools. The result is identical to the export's parallel pools and
    several times cheaper on CPU (PyTorch's max-pool cost grows with k^2).
    """

    def __init__(self, cin: int, cout: int, pool_sizes: tuple[int, ...] = (5, 9, 13)):
        super().__init__()
        if any(k % 2 == 0 for k in pool_sizes) or list(pool_sizes) != sorted(set(pool_sizes)):
            raise ValueError(f"pool sizes must be odd and strictly increasing, got {pool_sizes}")
        hidden = cin // 2
        self.conv1 = ConvAct(cin, hidden, 1)
        steps = [k_next - k_prev + 1 for k_prev, k_next in zip((1,) + tuple(pool_sizes), pool_sizes)]
        self.pools = nn.ModuleList([nn.MaxPool2d(k, stride=1, padding=k // 2) for k in steps])
        self.conv2 = ConvAct(hidden * (len(pool_sizes) + 1), cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        pooled = [x]
        for pool in self.pools:
            pooled.append(pool(pooled[-1]))
        return self.conv2(torch.cat(pooled, dim=1))


class CSPDarknet(nn.Module):
    """Depthwise CSPDarknet backbone; returns the stride 8, 16 and 32 feature maps."""

    def __init__(self, depth: float = NANO_DEPTH, width: float = NANO_WIDTH):
        super().__init__()
        c = int(width * 64)
        n = max(round(depth * 3), 1)
        self.stem = Focus(3, c)
        self.dark2 = nn.Sequential(DepthwiseSeparable(c, 2 * c, 3, 2), CSPLayer(2 * c, 2 * c, n))
        self.dark3 = nn.Sequential(DepthwiseSeparable(2 * c, 4 * c, 3, 2), CSPLayer(4 * c, 4 * c, 3 * n))
        self.dark4 = nn.Sequential(DepthwiseSeparable(4 * c, 8 * c, 3, 2), CSPLayer(8 * c, 8 * c, 3 * n))
        self.dark5 = nn.Sequential(
            DepthwiseSeparable(8 * c, 16 * c, 3, 2),
            SPPBottleneck(16 * c, 16 * c),
            CSPLayer(16 * c, 16 * c, n, shortcut=False),
        )
        self.out_channels = (4 * c, 8 * c, 16 * c)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.dark2(self.stem(x))
        c3 = self.dark3(x)
        c4 = self.dark4(c3)
        c5 = self.dark5(c4)
        return c3, c4, c5


class PAFPN(nn.Module):
    """Path aggregation FPN over the backbone's (stride 8, 16, 32) features; same channels out."""

    def __init__(self, channels: tuple[int, int, int], depth: float = NANO_DEPTH):
        super().__init__()
        c3, c4, c5 = channels
        n = round(3 * depth)
        # Registration order = ONNX execution order (top-down, then bottom-up).
        self.lateral_conv0 = ConvAct(c5, c4, 1)
        self.C3_p4 = CSPLayer(2 * c4, c4, n, shortcut=False)
        self.reduce_conv1 = ConvAct(c4, c3, 1)
        self.C3_p3 = CSPLayer(2 * c3, c3, n, shortcut=False)
        self.bu_conv2 = DepthwiseSeparable(c3, c3, 3, 2)
        self.C3_n3 = CSPLayer(2 * c3, c4, n, shortcut=False)
        self.bu_conv1 = DepthwiseSeparable(c4, c4, 3, 2)
        self.C3_n4 = CSPLayer(2 * c4, c5, n, shortcut=False)

    @staticmethod
    def _up(x: torch.Tensor) -> torch.Tensor:
        return F.interpolate(x, scale_factor=2.0, mode="nearest")

    def forward(
        self, feats: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c3, c4, c5 = feats
        top0 = self.lateral_conv0(c5)  # stride 32
        p4 = self.C3_p4(torch.cat((self._up(top0), c4), dim=1))  # stride 16
        top1 = self.reduce_conv1(p4)
        out8 = self.C3_p3(torch.cat((self._up(top1), c3), dim=1))  # stride 8
        out16 = self.C3_n3(torch.cat((self.bu_conv2(out8), top1), dim=1))
        out32 = self.C3_n4(torch.cat((self.bu_conv1(out16), top0), dim=1))
        return out8, out16, out32


class HeadLevel(nn.Module):
    """Decoupled head for one stride: class branch and box/objectness branch after a shared 1x1 stem."""

    def __init__(self, cin: int, hidden: int, num_classes: int):
        super().__init__()
        # Registration order = ONNX execution order: stem, cls convs, cls pred, reg convs, reg pred, obj pred.
        self.stem = ConvAct(cin, hidden, 1)
        self.cls_convs = nn.Sequential(DepthwiseSeparable(hidden, hidden), DepthwiseSeparable(hidden, hidden))
        self.cls_pred = nn.Conv2d(hidden, num_classes, 1)
        self.reg_convs = nn.Sequential(DepthwiseSeparable(hidden, hidden), DepthwiseSeparable(hidden, hidden))
        self.reg_pred = nn.Conv2d(hidden, 4, 1)
        self.obj_pred = nn.Conv2d(hidden, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Return ``(B, h * w, 5 + num_classes)``: raw box, sigmoid objectness, sigmoid classes, cells row-major.

        Channels last, the permute to cells x channels is free and the reshape needs no copy; the export's
        ``(B, C, h * w)`` then a transpose of the whole output cost ~10 % of the bf16 forward.
        """
        x = self.stem(x)
        cls = self.cls_pred(self.cls_convs(x))
        reg_feat = self.reg_convs(x)
        out = torch.cat((self.reg_pred(reg_feat), self.obj_pred(reg_feat).sigmoid(), cls.sigmoid()), dim=1)
        return out.permute(0, 2, 3, 1).reshape(out.shape[0], -1, out.shape[1])


class YOLOXNano(nn.Module):
    """YOLOX-Nano (COCO layout by default).

    Input: ``(B, 3, H, W)`` float tensor, BGR, raw 0-255, H and W multiples of 32.
    Output: ``(B, N, 5 + num_classes)`` exactly like the official ONNX export (see module docstring).
    """

    def __init__(
        self, num_classes: int = COCO_NUM_CLASSES, depth: float = NANO_DEPTH, width: float = NANO_WIDTH
    ):
        super().__init__()
        self.num_classes = num_classes
        self.backbone = CSPDarknet(depth, width)
        self.neck = PAFPN(self.backbone.out_channels, depth)
        hidden = int(256 * width)
        self.head = nn.ModuleList([HeadLevel(c, hidden, num_classes) for c in self.backbone.out_channels])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected a (B, 3, H, W) tensor, got shape {tuple(images.shape)}")
        h, w = images.shape[-2:]
        if h % STRIDES[-1] or w % STRIDES[-1]:
            raise ValueError(f"input height and width must be multiples of {STRIDES[-1]}, got {h}x{w}")
        feats = self.neck(self.backbone(images))
        return torch.cat([level(f) for level, f in zip(self.head, feats)], dim=1)


def num_anchors(height: int, width: int) -> int:
    """Number of output rows for an input of ``height`` x ``width`` (one anchor per cell per stride)."""
    return sum((height // s) * (width // s) for s in STRIDES)
