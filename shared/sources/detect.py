"""What kind of source a path is, and opening it: ``mopp replay/demo/slam-offline --source PATH``.

Kinds, tried in this order: a rosbag2 folder (``metadata.yaml``; or a ``.mcap``/``.db3`` file inside one),
an EuRoC ASL folder (``mav0/`` or its parent), a KITTI odometry sequence folder (``ROOT/sequences/NN`` with
``image_0/`` and ``calib.txt``). Anything else is one SourceError saying what was looked for.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.camera_source import CameraSource, SourceError
from shared.sources.euroc import EurocSource, euroc_root
from shared.sources.kitti import KittiSource, is_kitti_sequence
from shared.sources.options import add_source_arguments
from shared.sources.rosbag import RosbagSource, bag_folder

KINDS = ("rosbag", "euroc", "kitti")


def source_kind(path: str | Path) -> str:
    """``"rosbag"``, ``"euroc"`` or ``"kitti"``; SourceError for a path that is none of them."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if bag_folder(path) is not None:
        return "rosbag"
    if euroc_root(path) is not None:
        return "euroc"
    if is_kitti_sequence(path):
        return "kitti"
    hint = ""
    if (path / "sequences").is_dir():
        names = sorted(p.name for p in (path / "sequences").iterdir() if p.is_dir())[:5]
        hint = f" (a KITTI root: give the sequence folder, such as {path / 'sequences' / (names or ['NN'])[0]})"
    raise SourceError(f"{path}: not a camera source{hint}; expected a rosbag2 folder (metadata.yaml), an EuRoC "
                      "folder (mav0/cam0/data.csv) or a KITTI sequence folder (sequences/NN with image_0/, calib.txt)")


def open_source(path: str | Path, *, start: int | None = None, end: int | None = None,
                left_topic: str | None = None, right_topic: str | None = None) -> CameraSource:
    """Open ``path`` as the kind :func:`source_kind` finds (the topics apply to bags only)."""
    kind = source_kind(path)
    if kind == "rosbag":
        return RosbagSource.open(path, left_topic, right_topic, start, end)
    if left_topic or right_topic:
        raise SourceError(f"{path}: --left-topic/--right-topic apply to ROS 2 bags, and this is a {kind} folder")
    if kind == "euroc":
        return EurocSource.open(path, start, end)
    return KittiSource.open(path, start, end)


def source_from_args(args: argparse.Namespace, prog: str, env: str | None = None) -> CameraSource:
    """The source of ``--source`` or ``--kitti ROOT --sequence NN`` (SourceError/DatasetError names what is
    wrong); its warnings are printed on stderr, one line each, starting with ``prog``."""
    kitti = getattr(args, "kitti", None)
    if args.source and kitti:
        raise SourceError("give either --source PATH or --kitti ROOT --sequence NN, not both")
    if args.source:
        source = open_source(args.source, start=args.start, end=args.end,
                             left_topic=args.left_topic, right_topic=args.right_topic)
    elif kitti:
        source = KittiSource.from_root(kitti, args.sequence, args.start, args.end)
    else:
        where = f" (or set {env}SOURCE)" if env else ""
        raise SourceError(f"no dataset: pass --source PATH or --kitti ROOT --sequence NN{where}")
    for warning in source.warnings:
        print(f"{prog}: warning: {warning}", file=sys.stderr)
    return source


__all__ = ["KINDS", "add_source_arguments", "open_source", "source_from_args", "source_kind"]
