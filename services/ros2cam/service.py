"""``mopp ros2cam``: a live ROS 2 stereo camera, over rmw_zenoh, as MOPP's camera source.

A ROS 2 node without a ROS installation: it declares its liveliness like one (a node token and one
subscription token per topic, so ``ros2 node list`` and ``ros2 topic info`` see it) and subscribes to
two image topics (``sensor_msgs/Image`` or, with ``--compressed``, ``CompressedImage``) and their
``camera_info`` on rmw_zenoh's key layout (shared/ros2_wire.py; the type-hash field is a wildcard, so a
Humble publisher's ``TypeHashNotSupported`` matches too), and to a ``NavSatFix`` topic with
``--gnss-topic`` (published as GNSS fixes on ``mopp/camera/gnss``). Once both camera_infos are in it publishes the
calibration (rectifying when the images are raw: shared/sources/ros_image.py; the images that came before it,
up to 8 a side, are kept for it) and then every stereo pair
(matched by header stamp within half a frame period: services/ros2cam/pairing.py) on
``mopp/camera/stereo``, with the header stamps as timestamps: the camera-source protocol of
shared/camera_source.py. The end of the sequence goes out after ``--frames`` pairs, after ``--idle-end``
seconds without one, or when it is stopped.

What it cannot use (a corrupt message, an unknown encoding, an image whose size disagrees with its
camera_info, a camera_info that cannot be a stereo pair) is one log line per topic and cause, then counted
in ``mopp/stats/ros2cam``; the rest plays. Target: rmw_zenoh_cpp 0.2+ on Zenoh 1.x (Jazzy and later).
"""

from __future__ import annotations

import argparse
import asyncio
import time
from collections import deque

from services.ros2cam import options
from services.ros2cam.pairing import HISTORY, LEFT, RIGHT, StereoPairer
from shared.camera import StereoCamera
from shared.camera_source import (
    FINISHERS,
    finish_sequence,
    progress,
    send_frame,
    source_publishes,
    wait_for_services,
    wanted_services,
)
from shared.log import fields
from shared.messages import EndOfSequence, GnssFix
from shared.ros2_wire import (
    ADMIN_SPACE,
    dds_type_name,
    node_token,
    parse_attachment,
    subscription_token,
)
from shared.runtime import ServiceConfigError, ServiceContext, ServiceSpec, run_service
from shared.sources.rectify import StereoRectifier
from shared.sources.ros_image import (
    COMPRESSED_TYPE,
    IMAGE_TYPE,
    INFO_TYPE,
    NAVSAT_TYPE,
    CameraInfo,
    UnsupportedImage,
    grey,
    navsat_fix,
    stamp_seconds,
    stereo_camera,
)

SIDES = ("left", "right")
INBOX_SAMPLES = 8  # per topic: 0.8 s of a 10 Hz camera; when full, the oldest goes (counted)


def sibling_info(topic: str) -> str:
    """The camera_info topic beside an image topic (``/cam/left/image_raw`` -> ``/cam/left/camera_info``).

    >>> sibling_info("/stereo/left/image_raw/compressed")
    '/stereo/left/camera_info'
    """
    parent = topic.rstrip("/").rsplit("/", 1)[0]
    if parent.endswith("/image_raw") or parent.endswith("/image_rect"):
        parent = parent.rsplit("/", 1)[0]
    return f"{parent}/camera_info"


def check(args: argparse.Namespace) -> None:
    try:
        import rosbags  # noqa: F401 - the optional extra: CDR and type hashes
    except ImportError:
        raise ServiceConfigError("rosbags is not installed; pip install -e '.[ros2]'") from None
    if not 0 <= args.domain <= 232:
        raise ServiceConfigError(f"the ROS domain id must be in 0..232, got {args.domain}")
    for topic in (args.left_topic, args.right_topic, args.left_info, args.right_info, args.gnss_topic):
        if topic is not None and (not topic.strip("/") or any(c in topic for c in "*?#$ ")):
            raise ServiceConfigError(f"not a ROS 2 topic name: {topic!r}")
    if args.left_topic == args.right_topic:
        raise ServiceConfigError("--left-topic and --right-topic must differ")


class Ros2Camera:
    """The node's state: camera_infos, the calibration once both are in, the pairer, the counters."""

    def __init__(self, ctx: ServiceContext) -> None:
        from shared.ros2_wire import typestore

        args = self.args = ctx.args
        self.ctx = ctx
        self.store = typestore()
        self.image_type = COMPRESSED_TYPE if args.compressed else IMAGE_TYPE
        self.topics = {("image", LEFT): args.left_topic, ("image", RIGHT): args.right_topic,
                       ("info", LEFT): args.left_info or sibling_info(args.left_topic),
                       ("info", RIGHT): args.right_info or sibling_info(args.right_topic)}
        if args.gnss_topic:
            self.topics[("gnss", LEFT)] = args.gnss_topic
        self.infos: dict[int, CameraInfo] = {}
        self.calibration: StereoCamera | None = None
        self.rectifier: StereoRectifier | None = None
        self.pairer = StereoPairer()
        self.sent = 0
        self.last_pair = 0.0
        self.reported: set[tuple[str, str]] = set()
        self.sequence_numbers: dict[str, int] = {}
        self.early: deque = deque(maxlen=2 * HISTORY)  # (side, topic, msg) before the calibration, for it
        self.inboxes: list = []  # per topic; their drops (the oldest sample when one is full) are reported
        self.done = asyncio.Event()

    def msgtype(self, kind: str) -> str:
        return {"image": self.image_type, "info": INFO_TYPE, "gnss": NAVSAT_TYPE}[kind]

    def data_key(self, kind: str, topic: str) -> str:
        """The rmw_zenoh data key of ``topic``, any type hash (Jazzy's RIHS01, Humble's placeholder)."""
        return f"{self.args.domain}/{topic.strip('/')}/{dds_type_name(self.msgtype(kind))}/*"

    def declare(self) -> None:
        """The node's token and one subscription token per topic, then the four subscriptions."""
        bus, args = self.ctx.bus, self.args
        zid = str(bus.session.info.zid())
        bus.declare_alive(node_token(args.domain, zid, 0, args.node_namespace, args.node))
        for entity_id, ((kind, side), topic) in enumerate(self.topics.items(), start=1):
            msgtype = self.msgtype(kind)
            bus.declare_alive(subscription_token(args.domain, zid, 0, entity_id, args.node_namespace, args.node, topic,
                                                 msgtype, self.store.hash_rihs01(msgtype)))
            self.ctx.spawn(self.pump(kind, side, topic), f"ros2 {topic}")

    def report(self, topic: str, cause: str) -> None:
        """One log line per topic and cause; every occurrence counted."""
        self.ctx.stats.count(f"problems:{topic}")
        if (topic, cause) not in self.reported:
            self.reported.add((topic, cause))
            self.ctx.log.warning(f"{topic}: {cause} (further ones are counted in mopp/stats/ros2cam)",
                                 extra=fields(topic=topic))

    async def pump(self, kind: str, side: int, topic: str) -> None:
        inbox = self.ctx.bus.subscribe(self.data_key(kind, topic), maxsize=INBOX_SAMPLES)
        self.inboxes.append(inbox)
        async for sample in inbox:
            self.check_attachment(topic, sample.attachment)
            try:
                msg = self.store.deserialize_cdr(sample.payload, self.msgtype(kind))
            except Exception as exc:  # noqa: BLE001 - a corrupt message is one line, the rest plays
                self.report(topic, f"corrupt message ({type(exc).__name__})")
                continue
            if kind == "info":
                self.on_info(side, topic, msg)
            elif kind == "gnss":
                self.on_fix(msg)
            else:
                self.on_image(side, topic, msg)

    def check_attachment(self, topic: str, raw: bytes | None) -> None:
        """Count samples lost between publisher and here (the attachment's sequence numbers)."""
        try:
            sequence, _, _ = parse_attachment(raw)
        except ValueError as exc:
            self.report(topic, f"{exc} (rmw_zenoh would drop it; used anyway)")
            return
        last = self.sequence_numbers.get(topic)
        if last is not None and sequence > last + 1:
            self.ctx.stats.count("samples_lost", sequence - last - 1)
        self.sequence_numbers[topic] = sequence

    def on_info(self, side: int, topic: str, msg) -> None:
        info = CameraInfo.from_msg(msg)
        if self.calibration is not None:
            first = self.infos[side]
            if (info.width, info.height) != (first.width, first.height) or not (info.P == first.P).all():
                self.report(topic, "camera_info changed; the first one is kept")
            return
        self.infos[side] = info
        if len(self.infos) < 2:
            return
        try:
            self.calibration, self.rectifier = stereo_camera(self.infos[LEFT], self.infos[RIGHT],
                                                             self.topics[("info", LEFT)], self.topics[("info", RIGHT)])
        except Exception as exc:  # noqa: BLE001 - SourceError / a camera the model refuses: wait for a good one
            self.report(topic, str(exc))
            self.infos.clear()
            return
        self.ctx.send(self.ctx.keys.camera_calibration, self.calibration.to_message(self.args.sequence))
        self.ctx.log.info("calibration from camera_info", extra=fields(
            width=self.calibration.width, height=self.calibration.height, fx=round(self.calibration.fx, 2),
            baseline=round(self.calibration.baseline, 4), rectify=self.rectifier is not None))
        early, self.early = list(self.early), deque()
        for side, image_topic, image_msg in early:
            self.on_image(side, image_topic, image_msg)

    def on_fix(self, msg) -> None:
        fix = navsat_fix(msg)
        if fix is None:
            self.ctx.stats.count("gnss_without_fix")
            return
        self.ctx.send(self.ctx.keys.camera_gnss, GnssFix(self.args.sequence, *fix))
        self.ctx.stats.count("gnss_sent")

    def on_image(self, side: int, topic: str, msg) -> None:
        if self.calibration is None:  # kept until it comes, so the first pairs are not lost to the race
            if len(self.early) == self.early.maxlen:
                self.ctx.stats.count("images_before_calibration")  # the oldest kept one goes
            self.early.append((side, topic, msg))
            return
        try:
            image = grey(msg, self.image_type)
        except UnsupportedImage as exc:
            self.report(topic, str(exc))
            return
        if image.shape != (self.calibration.height, self.calibration.width):
            self.report(topic, f"image {image.shape[1]}x{image.shape[0]} disagrees with its camera_info "
                               f"({self.calibration.width}x{self.calibration.height}); skipped")
            return
        for stamp, left, right in self.pairer.add(side, stamp_seconds(msg.header), image):
            self.send(stamp, left, right)

    def send(self, stamp: float, left, right) -> None:
        if self.done.is_set():
            return
        if self.rectifier is not None:
            left, right = self.rectifier(left, right)
        send_frame(self.ctx, self.args.sequence, self.sent, stamp, left, right)
        self.sent += 1
        self.last_pair = time.monotonic()
        if self.args.frames and self.sent >= self.args.frames:
            self.done.set()

    async def until_done(self) -> None:
        while not self.done.is_set() and not self.ctx.stop.is_set():
            idle = self.args.idle_end and self.sent and time.monotonic() - self.last_pair > self.args.idle_end
            if idle:
                self.done.set()
            try:
                await asyncio.wait_for(self.done.wait(), 0.2)
            except TimeoutError:
                pass


def build(ctx: ServiceContext) -> ServiceSpec:
    camera = Ros2Camera(ctx)
    args = ctx.args

    def answer_calibration(request) -> None:
        if camera.calibration is None:
            request.reply_err(f"no calibration yet: waiting for {camera.topics[('info', LEFT)]} and "
                              f"{camera.topics[('info', RIGHT)]}")
        else:
            request.reply(camera.calibration.to_message(args.sequence).encode())

    async def main() -> int:
        wanted = wanted_services(args.wait_for)
        if wanted and not await wait_for_services(ctx.bus, wanted, args.wait_timeout, ctx.log, ctx.keys):
            return 1
        finishers = [name for name in FINISHERS if name in wanted]
        before = {name: await progress(ctx.bus, name, ctx.keys) for name in finishers}
        camera.declare()
        ctx.log.info(f"ROS 2 node {args.node_namespace.rstrip('/')}/{args.node} (domain {args.domain}) listening",
                     extra=fields(left=args.left_topic, right=args.right_topic))
        await camera.until_done()
        camera.done.set()
        if camera.sent:
            end = EndOfSequence(args.sequence, camera.sent, camera.sent - 1)
            if ctx.stop.is_set():
                ctx.send(ctx.keys.camera_end, end)  # stopped: say so, do not linger
            else:
                await finish_sequence(ctx, end, finishers, before, args.finish_timeout)
        ctx.log.info("camera done", extra=fields(frames=camera.sent, unmatched=camera.pairer.unmatched))
        return 0

    return ServiceSpec(
        publishes=source_publishes(ctx.keys),
        answers={ctx.keys.camera_calibration: answer_calibration}, main=main,
        stats=lambda: {"sequence": args.sequence, "frames": camera.sent, "unmatched": camera.pairer.unmatched,
                       "dropped_in_inbox": sum(inbox.dropped for inbox in camera.inboxes),
                       "calibrated": camera.calibration is not None, "admin_space": ADMIN_SPACE})


def main(argv: list[str] | None = None) -> int:
    return run_service(options.NAME, build, argv, check=check, parser=options.parser)
