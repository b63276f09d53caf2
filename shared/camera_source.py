"""The camera-source seam: what a stereo source is, and the bus protocol every source speaks.

A source (KITTI folder, EuRoC, ROS 2 bag: ``shared/sources/``; live ROS 2 topics: ``services/ros2cam``)
is a :class:`CameraSource`: a name, a rectified :class:`~shared.camera.StereoCamera`, its frames with
timestamps (seconds, one clock), its nominal rate, and optional GNSS fixes and IMU samples on the
same clock. The protocol around it, the same for every source (docs/sources.md):

1. wait until the consumers named in ``--wait-for`` are alive;
2. publish the calibration on ``mopp/camera/calibration`` and keep answering it as a queryable;
3. publish the frames on ``mopp/camera/stereo`` at camera rate (``rate`` times real time), the GNSS
   fixes on ``mopp/camera/gnss`` and the IMU batches on ``mopp/camera/imu`` interleaved by time;
4. publish ``mopp/camera/end`` and keep answering it until the finishers (SLAM, the detector) report
   the sequence finished in their stats, or a timeout passes.

The pure part (:func:`merge_streams`, :func:`imu_batches`) has no bus; the rest runs inside a service
of ``shared/runtime.py``.
"""

from __future__ import annotations

import asyncio
import heapq
import sys
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import zenoh

from shared.bus import Bus, Request
from shared.camera import StereoCamera
from shared.keys import DEFAULT, KeySpace, service_of_alive_key
from shared.kitti import DatasetError
from shared.log import fields
from shared.messages import EndOfSequence, GnssFix, ImuSamples, StereoFrame
from shared.runtime import Publish, ServiceContext, ServiceSpec

FINISHERS = ("slam", "detector")  # services whose work ends with mopp/camera/end: the source answers it for them
MAX_SKIP_LINES = 5  # a source broken all through gets a few lines and a count, not one line per frame
IMU_BATCH_S = 0.05  # IMU samples go out in batches of this many seconds (10 per batch at 200 Hz)
CALIBRATION_SETTLE_S = 0.2  # let subscribers take the calibration before the first frame


class SourceError(DatasetError):
    """A source on disk or on the wire is missing, incomplete or malformed; the message names the file or topic."""


@runtime_checkable
class CameraSource(Protocol):
    """A recorded stereo source: positions ``0..len-1``, each a rectified grey pair with a timestamp."""

    kind: str  # "kitti", "euroc", "rosbag": what detect_source found
    sequence: str  # the name on the bus (StereoFrame.sequence)
    calibration: StereoCamera  # of the rectified images read() returns
    rate_hz: float  # nominal camera rate (from the source, never assumed)
    timestamps: np.ndarray  # seconds, one per position
    frame_indices: np.ndarray  # frame numbers on the bus, one per position
    warnings: list[str]  # one line each, for what opening found and skipped (unpaired frames, bad packets)
    camera_height: float | None  # the left camera's height above the road (m), when the source knows it

    def __len__(self) -> int: ...

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The rectified (left, right) uint8 pair at position ``i``; SourceError names an unreadable one."""
        ...

    def gnss(self) -> list[GnssFix]:
        """The source's GNSS fixes (empty when it has none)."""
        ...

    def imu(self) -> list[ImuSamples]:
        """The source's IMU samples in batches (empty when it has none)."""
        ...


def frame_rate(timestamps: Sequence[float] | np.ndarray, default: float = 0.0) -> float:
    """The nominal rate: 1 / the median frame interval (``default`` with fewer than two frames).

    >>> frame_rate([0.0, 0.1, 0.2, 0.51, 0.61])
    10.0
    """
    steps = np.diff(np.asarray(timestamps, dtype=np.float64))
    steps = steps[steps > 0]
    return round(float(1.0 / np.median(steps)), 6) if len(steps) else default


def imu_batches(sequence: str, timestamps: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                batch_s: float = IMU_BATCH_S) -> list[ImuSamples]:
    """IMU rows cut into :class:`ImuSamples` batches of ``batch_s`` seconds each (by time, in order).

    >>> batches = imu_batches("s", np.arange(10) * 0.01, np.zeros((10, 3)), np.ones((10, 3)), 0.05)
    >>> [len(b.timestamps) for b in batches]
    [5, 5]
    """
    if len(timestamps) == 0:
        return []
    slot = np.floor((timestamps - timestamps[0]) / batch_s + 1e-9).astype(np.int64)
    cuts = np.flatnonzero(np.diff(slot)) + 1
    return [ImuSamples(sequence, timestamps[a:b].tolist(), gyro[a:b].tolist(), accel[a:b].tolist())
            for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(timestamps)])]


def merge_streams(source: CameraSource) -> Iterator[tuple[float, str, Any]]:
    """Every item of the source in time order: ``(t, "frame", position)``, ``(t, "gnss", GnssFix)`` and
    ``(t, "imu", ImuSamples)`` (a batch at its first sample's time); side streams before a frame of the
    same time."""
    frames = ((float(t), 2, "frame", i) for i, t in enumerate(source.timestamps))
    gnss = ((float(f.timestamp), 0, "gnss", f) for f in source.gnss())
    imu = ((float(b.timestamps[0]), 1, "imu", b) for b in source.imu())
    for t, _, kind, item in heapq.merge(frames, gnss, imu, key=lambda entry: (entry[0], entry[1])):
        yield t, kind, item


# --- the bus protocol -----------------------------------------------------------------------------


def source_publishes(keys: KeySpace) -> dict[str, Publish]:
    """The keys a camera source sends on: frames drop when congested, nothing else does."""
    return {keys.camera_stereo: Publish(zenoh.Priority.DATA, drop_when_congested=True),
            keys.camera_end: Publish(), keys.camera_calibration: Publish(),
            keys.camera_gnss: Publish(), keys.camera_imu: Publish()}


def source_spec(keys: KeySpace, calibration: StereoCamera, sequence: str, main: Callable,
                stats: Callable[[], dict], camera_height: float | None = None) -> ServiceSpec:
    """The ServiceSpec of a recorded camera source: what it publishes, the calibration it answers, its ``main``."""
    message = calibration.to_message(sequence, camera_height)
    return ServiceSpec(publishes=source_publishes(keys),
                       answers={keys.camera_calibration: lambda request: request.reply(message.encode())},
                       main=main, stats=stats)


def wanted_services(wait_for: str) -> list[str]:
    """``--wait-for`` as a list of names ('' = none)."""
    return [n.strip() for n in wait_for.split(",") if n.strip()]


async def announce(ctx: ServiceContext, calibration: StereoCamera, sequence: str,
                   camera_height: float | None = None) -> None:
    """Publish the calibration once the frame channel has a listener (or after 5 s)."""
    await ctx.wait_for_listeners(ctx.keys.camera_stereo, 5.0)
    ctx.send(ctx.keys.camera_calibration, calibration.to_message(sequence, camera_height))
    await asyncio.sleep(CALIBRATION_SETTLE_S)


async def wait_for_services(bus: Bus, names: list[str], timeout: float, log, keys: KeySpace = DEFAULT) -> bool:
    deadline = time.monotonic() + timeout
    while True:
        alive = {service_of_alive_key(k) for k in await bus.alive_keys(keys.alive_pattern, 1.0)}
        if set(names) <= alive:
            return True
        if time.monotonic() > deadline:
            log.error(f"{', '.join(names)} did not come up within {timeout:.0f} s",
                      extra=fields(missing=",".join(sorted(set(names) - alive))))
            return False
        await asyncio.sleep(0.2)


async def progress(bus: Bus, service: str, keys: KeySpace = DEFAULT) -> tuple[int, float]:
    """(sequences ``service`` has finished, when its process started) from ``mopp/stats/<service>``; (0, 0)
    if silent."""
    for reply in await bus.get(keys.stats(service), timeout=2.0):
        if reply.ok:
            try:
                body: Any = reply.json()  # checked by the except below: a stats reply of another shape is skipped
                return int(body["counters"].get("sequences_finished", 0)), time.time() - float(body["uptime_s"])
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
    return 0, 0.0


def serve_end(bus: Bus, end: bytes, keys: KeySpace = DEFAULT) -> zenoh.Queryable:
    """Answer ``mopp/camera/end`` with the encoded end message (for a SLAM that missed it)."""
    async def answer_end(request: Request) -> None:
        request.reply(end)

    return bus.serve(keys.camera_end, answer_end)


async def wait_until_finished(bus: Bus, service: str, before: tuple[int, float], deadline: float, log,
                              keys: KeySpace = DEFAULT) -> bool:
    """Wait until ``service`` has finished one more sequence than ``before`` (a restarted one counts afresh),
    at most until ``deadline`` (monotonic)."""
    while time.monotonic() < deadline:
        finished, started = await progress(bus, service, keys)
        restarted = started > before[1] + 1.0
        if finished > (0 if restarted else before[0]):
            return True
        await asyncio.sleep(0.5)
    log.warning(f"{service} did not report the sequence finished", extra=fields(service=service))
    return False


async def finish_sequence(ctx: ServiceContext, end: EndOfSequence, finishers: list[str],
                          before: dict[str, tuple[int, float]], finish_timeout: float) -> None:
    """Publish the end, then answer it until every finisher has reported the sequence finished."""
    # Answerable before it is published: a service that asks in between (just restarted) gets it too.
    end_queryable = serve_end(ctx.bus, end.encode(), ctx.keys) if finishers else None
    ctx.send(ctx.keys.camera_end, end)
    await asyncio.sleep(0.5)  # let the last messages leave before the session closes
    if end_queryable is None:
        return
    try:
        deadline = time.monotonic() + finish_timeout
        for name in finishers:
            await wait_until_finished(ctx.bus, name, before[name], deadline, ctx.log, ctx.keys)
    finally:
        end_queryable.undeclare()


def send_frame(ctx: ServiceContext, sequence: str, index: int, timestamp: float,
               left: np.ndarray, right: np.ndarray) -> None:
    ctx.send(ctx.keys.camera_stereo, StereoFrame.from_arrays(sequence, index, timestamp, left, right))
    ctx.stats.count("frames_sent")


async def publish_recorded(ctx: ServiceContext, source: CameraSource, rate: float,
                           bar=None, prog: str = "mopp replay",
                           pace: Callable[[], Awaitable[float]] | None = None) -> tuple[int, list[str]]:
    """Publish every readable frame, GNSS fix and IMU batch on schedule (``rate`` x real time, 0 = flat out);
    returns (frames sent, the frames that could not be read). ``bar`` (a tqdm bar) counts the frames and
    shows the first few skipped ones, each one line starting with ``prog``.

    ``pace``, when given, is awaited before each frame and returns the seconds it held the frame back (the
    replay's ``--max-queued``: wait for slow consumers); the schedule moves on by that much, so the frames after
    a pause keep the camera's spacing instead of going out in a burst."""
    started = time.monotonic()
    t0 = float(source.timestamps[0]) if len(source) else 0.0
    sent = 0
    skipped: list[str] = []
    for t, kind, item in merge_streams(source):
        if ctx.stop.is_set():
            break
        if pace is not None and kind == "frame":
            started += await pace()
        wait = started + (t - t0) / rate - time.monotonic() if rate > 0 else 0.0
        if wait > 0:
            await asyncio.sleep(wait)
        if kind == "gnss":
            ctx.send(ctx.keys.camera_gnss, item)
            ctx.stats.count("gnss_sent")
            continue
        if kind == "imu":
            ctx.send(ctx.keys.camera_imu, item)
            ctx.stats.count("imu_batches_sent")
            continue
        i = int(item)
        try:
            left, right = source.read(i)
        except DatasetError as exc:
            skipped.append(str(exc))
            if bar is not None and len(skipped) <= MAX_SKIP_LINES:
                bar.write(f"{prog}: frame {int(source.frame_indices[i])} skipped: {exc}", file=sys.stderr)
        else:
            send_frame(ctx, source.sequence, int(source.frame_indices[i]), float(source.timestamps[i]), left, right)
            sent += 1
        if bar is not None:
            bar.update(1)
        if rate <= 0:
            await asyncio.sleep(0)  # stay responsive to queries while flooding
    return sent, skipped


def report_skipped(prog: str, skipped: list[str]) -> None:
    if skipped:
        print(f"{prog}: {len(skipped)} unreadable frame(s) skipped (first: {skipped[0]})", file=sys.stderr)


__all__ = ["FINISHERS", "CameraSource", "SourceError", "announce", "finish_sequence", "frame_rate",
           "imu_batches", "merge_streams", "progress", "publish_recorded", "report_skipped", "send_frame",
           "serve_end", "source_publishes", "source_spec", "wait_for_services", "wait_until_finished",
           "wanted_services"]
