"""The MCAP message log (`runtime backend --mcap LOG`): every transport sample the backend received
and, beside them, what it published, all as ROS 2 messages with `ros2msg` schemas, so Foxglove
and ROS 2 tools decode every channel. Replays (`--replay LOG`) read the received samples back.
The layout is specified in docs/formats/message_log.md."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from edgemap import ros2_types

# A received sample's key -> its channel's topic: the zenoh-bridge-ros2dds rule (a ROS 2 topic is
# its key with a leading slash), so the topic names are valid ROS 2 names.
_TOPIC_PREFIX = "/"


def sample_topic(key: str) -> str:
    return _TOPIC_PREFIX + key


class McapMessageLog:
    """Writes the log. `write(key, payload, t_ns)` logs one received sample as an
    `edgemap_msgs/msg/SensorPacket` (the bytes kept exactly, malformed ones too); `describe`, when
    given, fills the packet's decoded fields (`describe(key, payload) -> dict` of SensorPacket
    fields; the backend's runtime.backend.ros2.describe_sample). `write_message` logs a ROS 2
    message the backend published. Log and publish time = the time given (receive / publish
    time, ns since the epoch)."""

    def __init__(self, path: str | Path, describe: Callable[[str, bytes], dict] | None = None):
        try:
            from mcap.writer import Writer
        except ImportError:
            raise RuntimeError("writing an MCAP message log needs the 'mcap' package (pip install mcap)") from None
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.describe = describe
        self._f = open(self.path, "wb")
        self._w = Writer(self._f)
        self._w.start(profile="ros2", library="edgemap")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def _channel(self, topic: str, typename: str) -> int:
        if topic not in self._channels:
            if typename not in self._schemas:
                self._schemas[typename] = self._w.register_schema(
                    typename, "ros2msg", ros2_types.definition(typename).encode())
            self._channels[topic] = self._w.register_channel(topic, "cdr", self._schemas[typename])
        return self._channels[topic]

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        payload = bytes(payload)
        fields = dict(decoded=False, error="", sensor_id=0, seq=0, stamp=0.0, end_of_stream=False,
                      objects=[], segments=[])
        if self.describe is not None:
            fields.update(self.describe(key, payload))
        m = ros2_types.msg(ros2_types.SENSOR_PACKET, key=key, data=np.frombuffer(payload, np.uint8), **fields)
        self.write_message(sample_topic(key), ros2_types.SENSOR_PACKET, m, t_ns)

    def write_message(self, topic: str, typename: str, message, t_ns: int) -> None:
        self._w.add_message(self._channel(topic, typename), t_ns, ros2_types.serialize(message, typename), t_ns)

    def close(self) -> None:
        if not self._f.closed:
            self._w.finish()
            self._f.close()


# Channels without a schema whose messages are the bare packet bytes, topic = key: read too.
RAW_ENCODINGS = ("edgemap.frame_packet.v1", "edgemap.segment_packet.v1")


def read_mcap_messages(path: str | Path):
    """Yield (key, payload bytes, log time ns) of every received sample in a message log, in
    log-time order; the channels of what the backend published are skipped."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema is None and channel.message_encoding in RAW_ENCODINGS:
                yield channel.topic, bytes(message.data), message.log_time
                continue
            if schema is None or schema.name != ros2_types.SENSOR_PACKET:
                continue
            try:
                sample = ros2_types.deserialize(message.data, ros2_types.SENSOR_PACKET)
            except Exception as e:  # rosbags raises its SerdeError and struct errors alike
                raise ValueError(f"{path}: channel {channel.topic!r}: a message does not decode as "
                                 f"{ros2_types.SENSOR_PACKET} ({e})") from None
            yield sample.key, sample.data.tobytes(), message.log_time
