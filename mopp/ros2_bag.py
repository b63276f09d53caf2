"""A rosbag2 on disk (MCAP storage, ``metadata.yaml``, ROS 2 CDR messages) for ``mopp record --ros2 DIR``.

Written with rosbags' rosbag2 writer (``rosbags.rosbag2.Writer``, storage plugin MCAP, bag format version 9,
what Jazzy's ``ros2 bag`` writes), not with the ``mcap`` package alone: a bag that ``ros2 bag play`` takes needs
``metadata.yaml`` (topics, types, offered QoS, message counts, start and duration) beside the MCAP file and the
``ros2msg`` schemas with RIHS01 type hashes in it, and rosbags writes all three from the same type store the
live bridge serialises with (shared/ros2_wire.py). Each message's log time is its data stamp, so a replay
plays at the data's pace.

State topics (:data:`LATCHED`) are offered transient-local, so ``ros2 bag play`` re-publishes them to
subscribers that join late, as the live bridge does (mopp/ros2.py).
"""

from __future__ import annotations

from pathlib import Path

LATCHED = frozenset({"/tf_static"})


def _qos(transient_local: bool):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=9223372036, nsec=854775807)  # rclcpp's "infinite" duration, as ros2 bag writes it
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if transient_local else 10,
               reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               deadline=never, lifespan=never, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=never, avoid_ros_namespace_conventions=False)


class Ros2Bag:
    """``with Ros2Bag(directory, store) as bag: bag.write(topic, msgtype, cdr, stamp_ns)``; the directory must
    not exist yet (rosbags never overwrites a bag)."""

    def __init__(self, directory: str | Path, store) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(directory)
        self.store = store
        self.writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self.connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> Ros2Bag:
        self.writer.open()
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def write(self, topic: str, msgtype: str, cdr: bytes, stamp_ns: int) -> None:
        connection = self.connections.get(topic)
        if connection is None:
            connection = self.connections[topic] = self.writer.add_connection(
                topic, msgtype, typestore=self.store, offered_qos_profiles=[_qos(topic in LATCHED)])
        self.writer.write(connection, int(stamp_ns), cdr)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


__all__ = ["LATCHED", "Ros2Bag"]
