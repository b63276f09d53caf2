"""``mopp replay``: publish a KITTI-layout stereo sequence on the bus, paced like the camera.

The dataset is validated completely (folders, counts, calibration, every image decodable) before
the first message goes out, so a broken dataset is a clear error naming the file, never half a
replay. Then: calibration (published and answered on ``mopp/camera/calibration``), every stereo
pair on ``mopp/camera/stereo`` at ``--rate`` times real time, and ``mopp/camera/end``.

With ``--no-verify`` an image that turns out unreadable during the replay is skipped with one line
naming it (SLAM and the detector see a dropped frame); the replay goes on, sends its end message,
and exits with code 2 so that a script notices. No router: one line and code 1, like ``mopp plan``.

The end of the sequence is also state: when SLAM is among ``--wait-for``, the replay keeps answering
``mopp/camera/end`` after sending it, until SLAM reports the sequence finished (``mopp/stats/slam``,
``sequences_finished``) or ``--finish-timeout`` passes. A SLAM that was down when the end went out
asks for it when it comes back and runs its final optimisation then.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time

import zenoh
from tqdm import tqdm

from shared import keys
from shared.bus import Bus, Request
from shared.config import add_bus_arguments, bus_config_from_args
from shared.kitti import DatasetError, KittiSequence
from shared.log import fields, setup_logging
from shared.messages import Calibration, EndOfSequence, StereoFrame
from shared.runtime import run_async


def calibration_message(seq: KittiSequence) -> Calibration:
    c = seq.calibration
    return Calibration(seq.sequence, c.fx, c.fy, c.cx, c.cy, c.baseline, c.width, c.height)


def verify_images(seq: KittiSequence, progress: bool = True) -> None:
    """Decode every image once so that a corrupt file stops the replay before it starts."""
    for i in tqdm(range(len(seq)), desc="checking images", unit="pair", disable=not progress, leave=False):
        seq.read(i)


def schedule(timestamps: list[float], rate: float) -> list[float]:
    """Seconds after the start at which each frame is due (``rate`` 0: all at once)."""
    if rate <= 0:
        return [0.0] * len(timestamps)
    t0 = timestamps[0]
    return [(t - t0) / rate for t in timestamps]


MAX_SKIP_LINES = 5  # a dataset broken all through gets a few lines and a count, not one line per frame


def replay_rate(text: str) -> float:
    """``--rate``: a finite number >= 0 (0 = as fast as possible)."""
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text[:40]!r}") from None
    if not math.isfinite(rate) or rate < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (0 = as fast as possible), got {text[:40]!r}")
    return rate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kitti", required=True, metavar="ROOT", help="KITTI odometry root (ROOT/sequences/NN)")
    parser.add_argument("--sequence", default="00", help="sequence number (default %(default)s)")
    parser.add_argument("--start", type=int, help="first frame (default 0)")
    parser.add_argument("--end", type=int, help="frame after the last one (exclusive; default: all)")
    parser.add_argument("--rate", type=replay_rate, default=1.0,
                        help="1 = real time (default), 2 = twice as fast, 0 = as fast as possible")
    parser.add_argument("--wait-for", default="slam,detector",
                        help="services that must be alive before frames go out ('' = none; default %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=120.0)
    parser.add_argument("--finish-timeout", type=float, default=300.0,
                        help="seconds to keep answering mopp/camera/end until SLAM has finished (default %(default)s)")
    parser.add_argument("--no-verify", action="store_true", help="skip decoding every image before the replay")
    parser.add_argument("--no-progress", action="store_true")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mopp replay", description=__doc__.splitlines()[0])
    add_bus_arguments(parser)
    add_arguments(parser)
    args = parser.parse_args(argv)
    log = setup_logging("replay")
    try:
        seq = KittiSequence.open(args.kitti, args.sequence, args.start, args.end)
        if not args.no_verify:
            verify_images(seq, progress=not args.no_progress)
    except DatasetError as exc:
        print(f"mopp replay: invalid dataset: {exc}", file=sys.stderr)
        return 2
    log.info("dataset ok", extra=fields(root=args.kitti, sequence=seq.sequence, frames=len(seq)))
    return run_async(replay(seq, args, log))


async def wait_for_services(bus: Bus, names: list[str], timeout: float, log) -> bool:
    deadline = time.monotonic() + timeout
    while True:
        alive = {keys.service_of_alive_key(k) for k in await bus.alive_keys(keys.ALIVE_PATTERN, 1.0)}
        if set(names) <= alive:
            return True
        if time.monotonic() > deadline:
            log.error("services not alive", extra=fields(missing=",".join(sorted(set(names) - alive))))
            return False
        await asyncio.sleep(0.2)


async def replay(seq: KittiSequence, args: argparse.Namespace, log) -> int:
    config = bus_config_from_args(args)
    try:
        bus = await Bus.open(config)
    except zenoh.ZError as exc:
        reason = str(exc).split(" at /", 1)[0]  # Zenoh appends its Rust source location
        print(f"mopp replay: cannot reach the router ({config.describe()}): {reason}", file=sys.stderr)
        return 1
    calibration = calibration_message(seq)

    async def answer_calibration(request: Request) -> None:
        request.reply(calibration.encode())

    try:
        bus.serve(keys.CAMERA_CALIBRATION, answer_calibration)
        # SLAM asks for a missed end whenever this token (re)appears, e.g. after a router restart.
        bus.declare_alive(keys.alive("replay"))
        wanted = [n.strip() for n in args.wait_for.split(",") if n.strip()]
        if wanted and not await wait_for_services(bus, wanted, args.wait_timeout, log):
            print(f"mopp replay: {', '.join(wanted)} did not come up within {args.wait_timeout:.0f} s",
                  file=sys.stderr)
            return 1
        frames = bus.publisher(keys.CAMERA_STEREO, priority=zenoh.Priority.DATA, drop_when_congested=True)
        control = bus.publisher(keys.CAMERA_END, priority=zenoh.Priority.INTERACTIVE_HIGH)
        await bus.wait_matching(frames, timeout=5.0)
        bus.put(keys.CAMERA_CALIBRATION, calibration.encode(), priority=zenoh.Priority.INTERACTIVE_HIGH)
        await asyncio.sleep(0.2)  # let subscribers take the calibration before the first frame
        slam_before = await slam_progress(bus)
        sent, skipped = await publish_frames(seq, frames, args.rate, not args.no_progress)
        end = EndOfSequence(seq.sequence, sent, int(seq.frame_indices[-1])).encode()
        # Answerable before it is published: a SLAM that asks in between (just restarted) gets it too.
        end_queryable = serve_end(bus, end) if "slam" in wanted else None
        control.put(end)
        log.info("replay done", extra=fields(frames=sent, skipped=len(skipped)))
        await asyncio.sleep(0.5)  # let the last messages leave before the session closes
        if end_queryable is not None:
            try:
                await wait_until_slam_finished(bus, slam_before, args.finish_timeout, log)
            finally:
                end_queryable.undeclare()
        if skipped:
            print(f"mopp replay: {len(skipped)} unreadable frame(s) skipped (first: {skipped[0]})", file=sys.stderr)
            return 2
        return 0
    finally:
        bus.close()


async def slam_progress(bus: Bus) -> tuple[int, float]:
    """(sequences SLAM has finished, when its process started) from ``mopp/stats/slam``; (0, 0) if silent."""
    for reply in await bus.get(keys.stats("slam"), timeout=2.0):
        if reply.ok:
            try:
                body = reply.json()
                return int(body["counters"].get("sequences_finished", 0)), time.time() - float(body["uptime_s"])
            except (ValueError, KeyError, TypeError, AttributeError):
                continue
    return 0, 0.0


def serve_end(bus: Bus, end: bytes) -> zenoh.Queryable:
    """Answer ``mopp/camera/end`` with the encoded end message (for a SLAM that missed it)."""
    async def answer_end(request: Request) -> None:
        request.reply(end)

    return bus.serve(keys.CAMERA_END, answer_end)


async def wait_until_slam_finished(bus: Bus, before: tuple[int, float], timeout: float, log) -> bool:
    """Wait until SLAM has finished one more sequence than ``before`` (a restarted SLAM counts afresh)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        finished, started = await slam_progress(bus)
        restarted = started > before[1] + 1.0
        if finished > (0 if restarted else before[0]):
            return True
        await asyncio.sleep(0.5)
    log.warning("slam did not report the sequence finished", extra=fields(waited_s=timeout))
    return False


async def publish_frames(seq: KittiSequence, publisher: zenoh.Publisher, rate: float,
                         progress: bool) -> tuple[int, list[str]]:
    """Publish every readable frame on schedule; returns (frames sent, what could not be read)."""
    due = schedule([float(t) for t in seq.timestamps], rate)
    started = time.monotonic()
    sent = 0
    skipped: list[str] = []
    with tqdm(total=len(seq), desc=f"replay {seq.sequence}", unit="frame", disable=not progress) as bar:
        for i in range(len(seq)):
            wait = started + due[i] - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            try:
                left, right = seq.read(i)
            except DatasetError as exc:
                skipped.append(str(exc))
                if len(skipped) <= MAX_SKIP_LINES:
                    bar.write(f"mopp replay: frame {int(seq.frame_indices[i])} skipped: {exc}", file=sys.stderr)
                bar.update(1)
                continue
            message = StereoFrame.from_arrays(seq.sequence, int(seq.frame_indices[i]), float(seq.timestamps[i]),
                                              left, right)
            publisher.put(message.encode())
            sent += 1
            bar.update(1)
            if rate <= 0:
                await asyncio.sleep(0)  # stay responsive to queries while flooding
    return sent, skipped
