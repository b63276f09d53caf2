"""Render a synthetic sequence and write it in the KITTI odometry layout (with a reusable cache).

Layout written under ``out``::

    sequences/NN/image_0/000000.png ...   left grey images
    sequences/NN/image_1/000000.png ...   right grey images
    sequences/NN/calib.txt                P0..P3 (P1[0,3] = -fx * baseline), like KITTI
    sequences/NN/times.txt                one timestamp per frame, 0.1 s steps
    sequences/NN/vehicles.json            the vehicles and per-frame ground-truth boxes (left image)
    sequences/NN/manifest.json            seed, generator version, parameters (written last)
    poses/NN.txt                          ground-truth camera-to-world 3x4 per frame, first the identity

A finished output is recognised by its manifest: same generator version and parameters (and the same
poses file content) means it is reused unless ``force``. The manifest is removed before rendering and
written after the last file, so an interrupted render is never mistaken for a finished one.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from mopp.synth.render import KITTI_CAMERA, Renderer, right_pose
from mopp.synth.route import FRAME_DT, ROUTES, Route, named_route, route_from_kitti_poses, truncate
from mopp.synth.town import Town, generate_town
from shared.camera import StereoCamera
from shared.kitti import write_poses_file

GENERATOR_VERSION = "2.1"  # 2.1: stop signs; 2.0: routes by name (short), new truck models, faster PNG settings
PNG_FLAGS = [  # fast: Huffman-only zlib (LZ matching gains little on sensor noise), "up" row filter
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    cv2.IMWRITE_PNG_FILTER,
    cv2.IMWRITE_PNG_FILTER_UP,
]


# Town settings per built-in route: the short drive passes few kerbs, so it parks more of them, and more
# trucks, so that tests on it see both classes.
ROUTE_TOWN: dict[str, dict[str, float]] = {"short": {"density": 0.9, "truck_share": 0.25}}


class SynthError(ValueError):
    """Invalid synthetic-sequence parameters or an output folder that cannot be used."""


@dataclass(frozen=True)
class SynthParams:
    """What defines a synthetic sequence (all of it goes into the manifest).

    ``route``: a built-in drive (``route.ROUTES``: "default" around two blocks, "short" once around one
    block and on past the start, "long" the default and on round the second block); ``poses``: a KITTI
    poses file to follow instead of a built-in route, subsampled by ``every``; ``frames``: keep at most
    this many frames; ``vehicles``: number of parked vehicles (None: by density).
    """

    sequence: str = "00"
    seed: int = 0
    frames: int | None = None
    poses: str | None = None
    every: int = 1
    vehicles: int | None = None
    route: str = "default"

    def validate(self) -> None:
        """Raise :class:`SynthError` naming the bad parameter."""
        if len(self.sequence) != 2 or not self.sequence.isdigit():
            raise SynthError(f"sequence must be two digits like '00', got {self.sequence!r}")
        if self.frames is not None and self.frames < 2:
            raise SynthError(f"frames must be >= 2, got {self.frames}")
        if self.every < 1:
            raise SynthError(f"every must be >= 1, got {self.every}")
        if self.vehicles is not None and self.vehicles < 0:
            raise SynthError(f"vehicles must be >= 0, got {self.vehicles}")
        if self.route not in ROUTES:
            raise SynthError(f"unknown route {self.route!r}; built-in routes: {', '.join(ROUTES)}")
        if self.poses is not None and self.route != "default":
            raise SynthError(f"route {self.route!r} and a poses file exclude each other: give one of them")
        if self.poses is not None and not Path(self.poses).is_file():
            raise SynthError(f"poses file not found: {self.poses}")


@dataclass(frozen=True)
class SynthResult:
    """Where the sequence is, whether a cached render was reused, its frame count and render time (s)."""

    root: Path
    sequence_dir: Path
    reused: bool
    frames: int
    seconds: float


def build_routes(params: SynthParams) -> tuple[Route, Route]:
    """(town route, rendered route) for ``params``.

    The town is always laid out for the whole (subsampled) drive, so ``--frames N`` renders exactly the
    first N frames of the full sequence.
    """
    if params.poses is not None:
        full = route_from_kitti_poses(params.poses, every=params.every)
        return full, truncate(full, min(params.frames, len(full.poses)) if params.frames else None)
    full = named_route(params.route)
    route = full
    if params.every > 1:
        route = Route(poses=route.poses[:: params.every], streets=route.streets)
    return full, truncate(route, min(params.frames, len(route.poses)) if params.frames else None)


def build_town(params: SynthParams, town_route: Route) -> Town:
    """The town of ``params`` laid out around ``town_route`` (the first of :func:`build_routes`)."""
    style = ROUTE_TOWN.get(params.route, {}) if params.poses is None else {}
    return generate_town(town_route, seed=params.seed, vehicles=params.vehicles, **style)


def calib_text(camera: StereoCamera) -> str:
    """KITTI calib.txt lines P0..P3 (P2/P3 repeat P0/P1: there are no colour cameras here)."""
    p0 = np.hstack([camera.K, np.zeros((3, 1))])
    p1 = p0.copy()
    p1[0, 3] = -camera.fx * camera.baseline
    lines = [
        f"{name}: " + " ".join(f"{v:.12e}" for v in p.reshape(-1))
        for name, p in (("P0", p0), ("P1", p1), ("P2", p0), ("P3", p1))
    ]
    return "\n".join(lines) + "\n"


def manifest_for(params: SynthParams, frames: int, camera: StereoCamera) -> dict:
    """The manifest dict (no timestamps, so equal parameters give equal manifests)."""
    poses_sha = None
    if params.poses is not None:
        poses_sha = hashlib.sha256(Path(params.poses).read_bytes()).hexdigest()
    p = asdict(params)
    p["poses"] = str(Path(params.poses).resolve()) if params.poses else None
    return {
        "generator": "mopp-synth",
        "version": GENERATOR_VERSION,
        "params": p,
        "poses_sha256": poses_sha,
        "frames": frames,
        "camera": asdict(camera),
        "frame_dt": FRAME_DT,
    }


def _is_complete(seq_dir: Path, poses_file: Path, expected: dict) -> bool:
    """True when ``seq_dir`` holds a finished render whose manifest matches ``expected`` (files counted)."""
    try:
        found = json.loads((seq_dir / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    if found != expected:
        return False
    n = expected["frames"]
    for sub in ("image_0", "image_1"):
        if len(list((seq_dir / sub).glob("*.png"))) != n:
            return False
    files = (seq_dir / "calib.txt", seq_dir / "times.txt", seq_dir / "vehicles.json", poses_file)
    return all(f.is_file() for f in files) and len(poses_file.read_text().splitlines()) == n


# Per-process job state: the renderer, poses, seed and output folder of the sequence being rendered.
_JOB: dict = {}


def _set_job(town: Town, camera: StereoCamera, poses: np.ndarray, seed: int, seq_dir: Path) -> None:
    """Build this process's renderer (also the initializer of spawned workers)."""
    _JOB.update(renderer=Renderer(town, camera), poses=poses, seed=seed, dir=seq_dir)


def _worker_init(*job) -> None:
    cv2.setNumThreads(1)  # the workers already use the cores
    _set_job(*job)


def _render_frame(index: int) -> tuple[int, list[dict]]:
    """Render and write stereo frame ``index``; returns its ground-truth vehicle boxes (left image)."""
    renderer: Renderer = _JOB["renderer"]
    pose = _JOB["poses"][index]
    seed = _JOB["seed"]
    name = f"{index:06d}.png"
    left = renderer.render(pose, noise_seed=hash_seed(seed, index, 0))
    right = renderer.render(right_pose(pose, renderer.cam.baseline), noise_seed=hash_seed(seed, index, 1))
    cv2.imwrite(str(_JOB["dir"] / "image_0" / name), left.image, PNG_FLAGS)
    cv2.imwrite(str(_JOB["dir"] / "image_1" / name), right.image, PNG_FLAGS)
    boxes = [
        {
            "id": v.id,
            "class": v.cls,
            "box": list(v.box),
            "visible_fraction": v.visible_fraction,
            "distance": v.distance,
        }
        for v in left.vehicles
    ]
    return index, boxes


def hash_seed(seed: int, frame: int, camera: int) -> int:
    """A per-image noise seed that does not depend on which worker renders it."""
    return int(np.random.SeedSequence([seed, frame, camera]).generate_state(1)[0])


def vehicles_document(town: Town, boxes: dict[int, list[dict]], sequence: str) -> dict:
    """The vehicles.json content: every vehicle and stop sign, and frame index -> visible ones (left image)."""
    return {
        "sequence": sequence,
        "classes": ["car", "truck", "stop sign"],
        "box_format": "x1 y1 x2 y2 pixels of the visible part, x2/y2 exclusive",
        "vehicles": [
            {
                "id": v.id,
                "class": v.cls,
                "position": [round(c, 4) for c in v.position],
                "yaw": round(v.yaw, 6),
                "size": [round(s, 4) for s in v.size],
            }
            for v in town.vehicles
        ],
        "signs": [
            {"id": v.id, "class": v.cls, "position": [round(c, 4) for c in v.position], "yaw": round(v.yaw, 6)}
            for v in town.signs
            if v.cls == "stop sign"
        ],
        "frames": {str(i): boxes[i] for i in sorted(boxes)},
    }


def streets_document(town_route: Route) -> dict:
    """The streets.json content: the true street network, as centreline polylines on the ground plane."""
    return {"frame": "ground plane (x, z) of the first camera, metres",
            "streets": [[[round(float(x), 3), round(float(z), 3)] for x, z in street] for street in town_route.streets]}


def render_sequence(
    out: str | Path,
    params: SynthParams = SynthParams(),
    force: bool = False,
    workers: int = 2,
    progress: bool = True,
    camera: StereoCamera | None = None,
) -> SynthResult:
    """Render ``params`` into the KITTI layout under ``out`` (or reuse a matching finished render).

    ``workers``: processes rendering frames in parallel (1 renders in this process); ``camera``: the
    stereo rig (default ``KITTI_CAMERA``, KITTI-like). Raises
    :class:`SynthError` on bad parameters. Returns a :class:`SynthResult`.
    """
    params.validate()
    camera = camera if camera is not None else KITTI_CAMERA
    if workers < 1:
        raise SynthError(f"workers must be >= 1, got {workers}")
    root = Path(out)
    seq_dir = root / "sequences" / params.sequence
    poses_file = root / "poses" / f"{params.sequence}.txt"
    t_start = time.perf_counter()
    town_route, route = build_routes(params)
    n = len(route.poses)
    expected = manifest_for(params, n, camera)
    if not force and _is_complete(seq_dir, poses_file, expected):
        return SynthResult(root, seq_dir, True, n, 0.0)
    (seq_dir / "manifest.json").unlink(missing_ok=True)
    for sub in ("image_0", "image_1"):
        shutil.rmtree(seq_dir / sub, ignore_errors=True)
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    poses_file.parent.mkdir(parents=True, exist_ok=True)
    town = build_town(params, town_route)
    job = (town, camera, route.poses, params.seed, seq_dir)
    boxes: dict[int, list[dict]] = {}
    try:
        for index, frame_boxes in _progress(_frames(n, workers, job), n, progress):
            boxes[index] = frame_boxes
    finally:
        _JOB.clear()
    (seq_dir / "calib.txt").write_text(calib_text(camera))
    (seq_dir / "times.txt").write_text("".join(f"{i * FRAME_DT:.6e}\n" for i in range(n)))
    write_poses_file(poses_file, route.poses)
    (seq_dir / "vehicles.json").write_text(json.dumps(vehicles_document(town, boxes, params.sequence)))
    (seq_dir / "streets.json").write_text(json.dumps(streets_document(town_route)))
    (seq_dir / "manifest.json").write_text(json.dumps(expected, indent=1, sort_keys=True))
    return SynthResult(root, seq_dir, False, n, time.perf_counter() - t_start)


def _frames(n: int, workers: int, job: tuple):
    """Yield (index, boxes) for every frame, rendered here or by a pool of worker processes.

    Workers are spawned, not forked: a fork after OpenCV started its thread pool deadlocks the child.
    """
    if workers == 1 or n < 8:
        _set_job(*job)
        for i in range(n):
            yield _render_frame(i)
        return
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_worker_init, initargs=job) as pool:
        yield from pool.imap(_render_frame, range(n), chunksize=4)


def _progress(items, total: int, enabled: bool):
    """Wrap ``items`` in a tqdm bar (frames, rate, ETA) when ``enabled`` and stderr is a terminal."""
    from shared.progress import on_terminal, progress_bar

    if not (enabled and on_terminal()):
        return items
    return progress_bar(items, total=total, desc="synth", unit="frame")
