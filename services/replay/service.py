"""``mopp replay``: publish a KITTI-layout stereo sequence on the bus, paced like the camera.

A service like the others (shared/runtime/): liveliness, ``mopp/stats/replay``, ``--log-level``, and
supervisable by ``mopp up --services ...,replay`` with its dataset as configuration (flags, or the
``MOPP_REPLAY_*`` environment variables). The dataset is validated completely (folders, counts,
calibration, every image decodable) before the process joins the bus, so a broken dataset is one clear
error naming the file, never half a replay. Then: calibration (published and answered on
``mopp/camera/calibration``), every stereo pair on ``mopp/camera/stereo`` at ``--rate`` times real time,
and ``mopp/camera/end``. It exits when done, or with ``--keep-serving`` (what ``mopp up`` passes, so that a
supervisor does not replay it again) keeps answering the calibration until stopped.

With ``--no-verify`` an image that turns out unreadable during the replay is skipped with one line
naming it (SLAM and the detector see a dropped frame); the replay goes on, sends its end message,
and exits with code 2 so that a script notices. Run by hand it gives up on a missing router after
``--router-timeout`` seconds with one line and code 1, like ``mopp plan``.

The end of the sequence is also state: when SLAM or the detector is among ``--wait-for``, the replay
keeps answering ``mopp/camera/end`` after sending it, until each of them reports the sequence finished
(``mopp/stats/<service>``, ``sequences_finished``) or ``--finish-timeout`` passes. A SLAM that was down
when the end went out asks for it when it comes back and runs its final optimisation then; a detector
closes its last edges.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
import time

import zenoh
from tqdm import tqdm

from services.replay.pacing import schedule, verify_images
from shared.bus import Bus, Request
from shared.keys import DEFAULT, KeySpace, service_of_alive_key
from shared.kitti import DatasetError, KittiSequence
from shared.log import fields
from shared.messages import EndOfSequence, StereoFrame
from shared.runtime import Publish, ServiceConfigError, ServiceContext, ServiceSpec, run_service

ENV = "MOPP_REPLAY_"  # MOPP_REPLAY_KITTI, _SEQUENCE, _RATE, _START, _END: the dataset as configuration
MAX_SKIP_LINES = 5  # a dataset broken all through gets a few lines and a count, not one line per frame
FINISHERS = ("slam", "detector")  # services whose work ends with mopp/camera/end: the replay answers it for them


# --rate's range besides 0 (as fast as possible): 1e-300 was accepted and would have spaced two frames 1e299 s apart.
MIN_RATE, MAX_RATE = 0.001, 1000.0


def replay_rate(text: str) -> float:
    """``--rate``: 0 (as fast as possible) or a number of times real time in [MIN_RATE, MAX_RATE]."""
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text[:40]!r}") from None
    if not math.isfinite(rate) or rate < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (0 = as fast as possible), got {text[:40]!r}")
    if rate != 0 and not MIN_RATE <= rate <= MAX_RATE:
        raise argparse.ArgumentTypeError(f"must be 0 (as fast as possible) or {MIN_RATE:g}..{MAX_RATE:g} times real "
                                         f"time, got {text[:40]!r}")
    return rate


def _env(name: str, default: str | None = None) -> str | None:
    return os.environ.get(ENV + name, default)


def _env_int(name: str) -> int | None:
    value = _env(name)
    return int(value) if value not in (None, "") else None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kitti", default=_env("KITTI"), metavar="ROOT",
                        help=f"KITTI odometry root (ROOT/sequences/NN; env {ENV}KITTI)")
    parser.add_argument("--sequence", default=_env("SEQUENCE", "00"),
                        help=f"sequence number (default %(default)s; env {ENV}SEQUENCE)")
    parser.add_argument("--start", type=int, default=_env_int("START"), help="first frame (default 0)")
    parser.add_argument("--end", type=int, default=_env_int("END"),
                        help="frame after the last one (exclusive; default: all)")
    parser.add_argument("--rate", type=replay_rate, default=_env("RATE", "1.0"),
                        help=f"1 = real time (default), 2 = twice as fast, 0 = as fast as possible (env {ENV}RATE)")
    parser.add_argument("--wait-for", default="slam,detector",
                        help="services that must be alive before frames go out ('' = none; default %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=120.0)
    parser.add_argument("--no-verify", action="store_true", help="skip decoding every image before the replay")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--keep-serving", action="store_true",
                        help="after the last frame keep answering the calibration until stopped (mopp up)")
    parser.add_argument("--finish-timeout", type=float, default=300.0,
                        help="seconds to keep answering mopp/camera/end until SLAM and the detector have finished "
                             "(default %(default)s)")
    parser.add_argument("--router-timeout", type=float, default=5.0,
                        help="seconds to wait for the router before giving up (-1: forever; default %(default)s)")


def open_dataset(args: argparse.Namespace) -> KittiSequence:
    """The validated sequence, before anything joins the bus; a bad one is a ServiceConfigError (names the file)."""
    if not args.kitti:
        raise ServiceConfigError(f"no dataset: pass --kitti ROOT (or set {ENV}KITTI)")
    try:
        seq = KittiSequence.open(args.kitti, args.sequence, args.start, args.end)
        if not args.no_verify:
            verify_images(seq, progress=not args.no_progress)
    except DatasetError as exc:
        raise ServiceConfigError(f"invalid dataset: {exc}") from None
    return seq


def build(ctx: ServiceContext) -> ServiceSpec:
    args, seq, keys = ctx.args, ctx.args.prepared, ctx.keys
    calibration = seq.calibration.to_message(seq.sequence)
    ctx.log.info("dataset ok", extra=fields(root=args.kitti, sequence=seq.sequence, frames=len(seq)))

    async def main() -> int:
        wanted = [n.strip() for n in args.wait_for.split(",") if n.strip()]
        if wanted and not await wait_for_services(ctx.bus, wanted, args.wait_timeout, ctx.log, keys):
            return 1
        await ctx.wait_for_listeners(keys.camera_stereo, 5.0)
        ctx.send(keys.camera_calibration, calibration)
        await asyncio.sleep(0.2)  # let subscribers take the calibration before the first frame
        finishers = [name for name in FINISHERS if name in wanted]
        before = {name: await progress(ctx.bus, name, keys) for name in finishers}
        sent, skipped = await publish_frames(ctx, seq, args.rate, not args.no_progress)
        end = EndOfSequence(seq.sequence, sent, int(seq.frame_indices[-1]))
        # Answerable before it is published: a service that asks in between (just restarted) gets it too.
        end_queryable = serve_end(ctx.bus, end.encode(), keys) if finishers else None
        ctx.send(keys.camera_end, end)
        ctx.log.info("replay done", extra=fields(frames=sent, skipped=len(skipped)))
        await asyncio.sleep(0.5)  # let the last messages leave before the session closes
        if end_queryable is not None:
            try:
                deadline = time.monotonic() + args.finish_timeout
                for name in finishers:
                    await wait_until_finished(ctx.bus, name, before[name], deadline, ctx.log, keys)
            finally:
                end_queryable.undeclare()
        if args.keep_serving:
            await ctx.stop.wait()
        if skipped:
            print(f"mopp replay: {len(skipped)} unreadable frame(s) skipped (first: {skipped[0]})", file=sys.stderr)
            return 2
        return 0

    return ServiceSpec(
        publishes={keys.camera_stereo: Publish(zenoh.Priority.DATA, drop_when_congested=True),
                   keys.camera_end: Publish(), keys.camera_calibration: Publish()},
        answers={keys.camera_calibration: lambda request: request.reply(calibration.encode())},
        main=main, stats=lambda: {"frames": len(seq), "sequence": seq.sequence})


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
                body = reply.json()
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


async def publish_frames(ctx: ServiceContext, seq: KittiSequence, rate: float,
                         progress: bool) -> tuple[int, list[str]]:
    """Publish every readable frame on schedule; returns (frames sent, what could not be read)."""
    due = schedule([float(t) for t in seq.timestamps], rate)
    started = time.monotonic()
    sent = 0
    skipped: list[str] = []
    with tqdm(total=len(seq), desc=f"replay {seq.sequence}", unit="frame", disable=not progress) as bar:
        for i in range(len(seq)):
            if ctx.stop.is_set():
                break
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
            ctx.send(ctx.keys.camera_stereo, StereoFrame.from_arrays(seq.sequence, int(seq.frame_indices[i]),
                                                                 float(seq.timestamps[i]), left, right))
            sent += 1
            ctx.stats.count("frames_sent")
            bar.update(1)
            if rate <= 0:
                await asyncio.sleep(0)  # stay responsive to queries while flooding
    return sent, skipped


def main(argv: list[str] | None = None) -> int:
    return run_service("replay", build, argv, add_arguments, check=open_dataset,
                       description="Publish a KITTI-layout stereo sequence on the bus, paced like the camera.")
