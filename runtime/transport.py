"""Pub/sub between the edge sensors and the backend: Eclipse Zenoh, plus an in-process twin.

Keys (one zenoh sample per camera frame, so the backend also learns of frames with no objects):

| key | payload |
|---|---|
| `edgemap/sensors/<id>/objects` | FramePacket: header + every ObjectMessage of the frame |
| `edgemap/sensors/<id>/segments` | SegmentPacket: header + the frame's SegmentMessages |
| `edgemap/sensors/<id>/static` | StaticPacket: a low-resolution labelled depth image of the static scene |

FramePacket layout, little-endian: magic 0xB2 (u8), version (u8), flags (u8; bit 0 = end of
stream), reserved (u8), sensor id (u16), seq (u16), stamp (f64), count (u16), CRC-32 of the
previous 18 bytes (u32), then `count` 84-byte ObjectMessages, each with its own CRC, so one
corrupted message costs that message and not the whole frame.
SegmentPacket: magic 0xB3, version, reserved x2, sensor id (u16), seq (u16), stamp (f64),
count (u16), CRC-32 (u32), then per segment a u32 length and the SegmentMessage bytes.

The sensor links' TLS, authentication and access control are zenoh's own, configured by
runtime.security (docs/security.md) and handed to ZenohTransport as extra settings.
StaticPacket (docs/formats/static_packet.md): magic 0xB4, version, reserved x2, sensor id
(u16), seq (u16), stamp (f64), width, height (u16), fx, fy, cx, cy (f32), body length (u32),
CRC-32 of header and body (u32), then the zlib-compressed body: width x height uint16 depth in
millimetres (0: no measurement, or a pixel of an object or a person), then width x height uint8
labels (STATIC_LABELS).
"""
from __future__ import annotations

import abc
import json
import logging
import math
import queue
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from edgemap.messages import OBJECT_MESSAGE_SIZE, MessageError, ObjectMessage, SegmentMessage

log = logging.getLogger(__name__)

KEY_ROOT = "edgemap/sensors"
FRAME_MAGIC = 0xB2
SEGMENT_PACKET_MAGIC = 0xB3
STATIC_PACKET_MAGIC = 0xB4
# The static scene's classes, by index: the label byte of a StaticPacket and of MAP.ply.
STATIC_LABELS = ("other", "floor", "wall", "ceiling")
STATIC_MAX_SIDE = 2048  # pixels: a larger static image is refused (a hostile size would allocate gigabytes)
PACKET_VERSION = 1
FLAG_END_OF_STREAM = 0x01

_HEAD = struct.Struct("<BBBBHHdH")
_CRC = struct.Struct("<I")
_LEN = struct.Struct("<I")


def sensor_of_key(key: str) -> int | None:
    """The sensor id a key names (`edgemap/sensors/<id>/...`), None for any other key. With
    access control on, zenoh lets sensor <id> publish only there, so the key is the id the
    link was authenticated for and a packet header naming another sensor is a spoof."""
    parts = str(key).split("/")
    if len(parts) != 4 or "/".join(parts[:2]) != KEY_ROOT or not parts[2].isdigit() or str(int(parts[2])) != parts[2]:
        return None
    return int(parts[2])


def objects_key(sensor_id: int) -> str:
    return f"{KEY_ROOT}/{int(sensor_id)}/objects"


def segments_key(sensor_id: int) -> str:
    return f"{KEY_ROOT}/{int(sensor_id)}/segments"


def static_key(sensor_id: int) -> str:
    return f"{KEY_ROOT}/{int(sensor_id)}/static"


ALL_OBJECTS = f"{KEY_ROOT}/*/objects"
ALL_SEGMENTS = f"{KEY_ROOT}/*/segments"
ALL_STATIC = f"{KEY_ROOT}/*/static"


@dataclass
class FramePacket:
    """One camera frame's object messages. `messages` holds raw 84-byte messages; `decode`
    splits them without decoding, so the backend can count each malformed one. With
    `decode(data, split=False)`, `messages` stays empty and `body` holds the messages' bytes
    as they came, for edgemap.messages.decode_object_messages (no object per message)."""

    sensor_id: int
    seq: int
    stamp: float
    messages: list[bytes] = field(default_factory=list)
    end_of_stream: bool = False
    body: bytes = b""  # decode(split=False): the count x 84 bytes of messages

    def encode(self) -> bytes:
        flags = FLAG_END_OF_STREAM if self.end_of_stream else 0
        head = _HEAD.pack(FRAME_MAGIC, PACKET_VERSION, flags, 0, self.sensor_id & 0xFFFF,
                          self.seq & 0xFFFF, float(self.stamp), len(self.messages))
        for m in self.messages:
            if len(m) != OBJECT_MESSAGE_SIZE:
                raise MessageError(f"frame packet: an object message has {len(m)} bytes, expected {OBJECT_MESSAGE_SIZE}")
        return head + _CRC.pack(zlib.crc32(head)) + b"".join(self.messages)

    @classmethod
    def decode(cls, data: bytes, split: bool = True) -> "FramePacket":
        n_head = _HEAD.size + _CRC.size
        if len(data) < n_head:
            raise MessageError(f"frame packet: length {len(data)} bytes is shorter than its {n_head}-byte header")
        head = data[:_HEAD.size]
        magic, version, flags, _, sensor, seq, stamp, count = _HEAD.unpack(head)
        if magic != FRAME_MAGIC:
            raise MessageError(f"frame packet: field 'magic' is {magic:#x}, expected {FRAME_MAGIC:#x}")
        if version != PACKET_VERSION:
            raise MessageError(f"frame packet: field 'version' is {version}, this backend reads {PACKET_VERSION}")
        if _CRC.unpack(data[_HEAD.size:n_head])[0] != zlib.crc32(head):
            raise MessageError("frame packet: field 'crc' does not match the header (corrupted bytes)")
        if len(data) != n_head + count * OBJECT_MESSAGE_SIZE:
            raise MessageError(f"frame packet: field 'count' says {count} messages but {len(data) - n_head} bytes follow the header")
        _check_stamp("frame packet", stamp)
        body = data[n_head:]
        if not split:
            return cls(sensor, seq, stamp, [], bool(flags & FLAG_END_OF_STREAM), bytes(body))
        msgs = [body[i * OBJECT_MESSAGE_SIZE:(i + 1) * OBJECT_MESSAGE_SIZE] for i in range(count)]
        return cls(sensor, seq, stamp, msgs, bool(flags & FLAG_END_OF_STREAM))

    @classmethod
    def from_messages(cls, sensor_id: int, seq: int, stamp: float, messages: list[ObjectMessage]) -> "FramePacket":
        return cls(sensor_id, seq, stamp, [m.encode() for m in messages])


def _check_stamp(what: str, stamp: float) -> None:
    """A stamp must be a finite number of seconds: NaN or infinity would poison the
    synchroniser's order and cannot be written to TRACKS.jsonl as JSON."""
    if not math.isfinite(stamp):
        raise MessageError(f"{what}: field 'stamp' is {stamp}, not a finite number of seconds")


@dataclass
class SegmentPacket:
    """One camera frame's segment messages (raw bytes, decoded one by one by the backend)."""

    sensor_id: int
    seq: int
    stamp: float
    segments: list[bytes] = field(default_factory=list)

    def encode(self) -> bytes:
        head = _HEAD.pack(SEGMENT_PACKET_MAGIC, PACKET_VERSION, 0, 0, self.sensor_id & 0xFFFF,
                          self.seq & 0xFFFF, float(self.stamp), len(self.segments))
        parts = [head, _CRC.pack(zlib.crc32(head))]
        for s in self.segments:
            parts += [_LEN.pack(len(s)), s]
        return b"".join(parts)

    @classmethod
    def decode(cls, data: bytes) -> "SegmentPacket":
        n_head = _HEAD.size + _CRC.size
        if len(data) < n_head:
            raise MessageError(f"segment packet: length {len(data)} bytes is shorter than its header")
        head = data[:_HEAD.size]
        magic, version, _, _, sensor, seq, stamp, count = _HEAD.unpack(head)
        if magic != SEGMENT_PACKET_MAGIC:
            raise MessageError(f"segment packet: field 'magic' is {magic:#x}, expected {SEGMENT_PACKET_MAGIC:#x}")
        if version != PACKET_VERSION:
            raise MessageError(f"segment packet: field 'version' is {version}, this backend reads {PACKET_VERSION}")
        if _CRC.unpack(data[_HEAD.size:n_head])[0] != zlib.crc32(head):
            raise MessageError("segment packet: field 'crc' does not match the header (corrupted bytes)")
        _check_stamp("segment packet", stamp)
        segs, pos = [], n_head
        for _ in range(count):
            if pos + _LEN.size > len(data):
                raise MessageError(f"segment packet: field 'count' says {count} segments but the bytes end early")
            (n,) = _LEN.unpack_from(data, pos)
            pos += _LEN.size
            if pos + n > len(data):
                raise MessageError(f"segment packet: a segment's field 'length' ({n}) runs past the end")
            segs.append(data[pos:pos + n])
            pos += n
        if pos != len(data):
            raise MessageError(f"segment packet: {len(data) - pos} bytes after the last segment")
        return cls(sensor, seq, stamp, segs)

    @classmethod
    def from_messages(cls, sensor_id: int, seq: int, stamp: float, segments: list[SegmentMessage]) -> "SegmentPacket":
        return cls(sensor_id, seq, stamp, [s.encode() for s in segments])


_STATIC_HEAD = struct.Struct("<BBBBHHdHHffffI")


@dataclass
class StaticPacket:
    """One camera's view of the static scene: a low-resolution depth image (metres, 0 where
    nothing static was measured) with a class label per pixel, and its pinhole intrinsics."""

    sensor_id: int
    seq: int
    stamp: float
    depth_m: np.ndarray  # (H, W) float, 0 = unknown
    labels: np.ndarray  # (H, W) uint8 indices into STATIC_LABELS
    K: np.ndarray  # (3, 3) of this image

    def encode(self) -> bytes:
        h, w = self.depth_m.shape
        mm = np.clip(np.round(np.nan_to_num(self.depth_m, nan=0.0) * 1000.0), 0, 65535).astype("<u2")
        body = zlib.compress(mm.tobytes() + np.asarray(self.labels, np.uint8).tobytes(), 6)
        K = self.K
        head = _STATIC_HEAD.pack(STATIC_PACKET_MAGIC, PACKET_VERSION, 0, 0, self.sensor_id & 0xFFFF, self.seq & 0xFFFF,
                                 float(self.stamp), w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], len(body))
        return head + _CRC.pack(zlib.crc32(body, zlib.crc32(head))) + body

    @classmethod
    def decode(cls, data: bytes) -> "StaticPacket":
        n_head = _STATIC_HEAD.size + _CRC.size
        if len(data) < n_head:
            raise MessageError(f"static packet: length {len(data)} bytes is shorter than its {n_head}-byte header")
        head = data[:_STATIC_HEAD.size]
        magic, version, _, _, sensor, seq, stamp, w, h, fx, fy, cx, cy, n_body = _STATIC_HEAD.unpack(head)
        if magic != STATIC_PACKET_MAGIC:
            raise MessageError(f"static packet: field 'magic' is {magic:#x}, expected {STATIC_PACKET_MAGIC:#x}")
        if version != PACKET_VERSION:
            raise MessageError(f"static packet: field 'version' is {version}, this backend reads {PACKET_VERSION}")
        if len(data) != n_head + n_body:
            raise MessageError(f"static packet: field 'length' says {n_body} body bytes but {len(data) - n_head} follow")
        body = data[n_head:]
        if _CRC.unpack(data[_STATIC_HEAD.size:n_head])[0] != zlib.crc32(body, zlib.crc32(head)):
            raise MessageError("static packet: field 'crc' does not match (corrupted bytes)")
        _check_stamp("static packet", stamp)
        if not (0 < w <= STATIC_MAX_SIDE and 0 < h <= STATIC_MAX_SIDE):
            raise MessageError(f"static packet: field 'width'/'height' is {w}x{h}, expected 1-{STATIC_MAX_SIDE} each")
        if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
            raise MessageError(f"static packet: field 'fx'/'fy'/'cx'/'cy' ({fx}, {fy}, {cx}, {cy}) is not a pinhole camera")
        raw = _inflate(body, 3 * w * h)
        depth = np.frombuffer(raw, "<u2", w * h).reshape(h, w).astype(np.float32) / 1000.0
        labels = np.frombuffer(raw, np.uint8, w * h, 2 * w * h).reshape(h, w).copy()
        if labels.size and labels.max() >= len(STATIC_LABELS):
            raise MessageError(f"static packet: field 'labels' holds {labels.max()}, expected < {len(STATIC_LABELS)}")
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float)
        return cls(sensor, seq, stamp, depth, labels, K)


def _inflate(body: bytes, size: int) -> bytes:
    """zlib body of exactly `size` bytes, inflated no further than that (a small packet
    that would inflate to gigabytes is refused, not unpacked)."""
    d = zlib.decompressobj()
    try:
        raw = d.decompress(body, size)
    except zlib.error as e:
        raise MessageError(f"static packet: field 'body' is not zlib data ({e})") from None
    if len(raw) != size or d.unconsumed_tail or not d.eof:
        raise MessageError(f"static packet: field 'body' does not inflate to the {size} bytes its size says")
    return raw


class Transport(abc.ABC):
    """The interface both transports offer: publish bytes on a key, receive from key patterns.

    Received samples are (key, payload bytes) in one queue bounded in samples (`queue_size`) and
    in bytes (`queue_bytes`), so a flood of large packets cannot hold gigabytes; what does not
    fit is dropped and counted (`dropped_full`). `receive` waits at most `timeout` seconds, so
    every caller's loop stays bounded.
    """

    def __init__(self, queue_size: int = 10000, queue_bytes: int = 64 << 20):
        self._inbox: queue.Queue = queue.Queue(maxsize=queue_size)
        self.queue_bytes = int(queue_bytes)
        self._queued_bytes = 0
        self._lock = threading.Lock()  # samples arrive on the transport's own threads
        self.dropped_full = 0

    def _deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self._queued_bytes + len(payload) > self.queue_bytes:
                self.dropped_full += 1  # a backend that cannot keep up loses the newest samples
                return
            try:
                self._inbox.put_nowait((key, payload))
            except queue.Full:
                self.dropped_full += 1
                return
            self._queued_bytes += len(payload)

    def receive(self, timeout: float = 0.1) -> tuple[str, bytes] | None:
        try:
            key, payload = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        with self._lock:
            self._queued_bytes -= len(payload)
        return key, payload

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes) -> None:
        """Send `payload` on `key`."""

    @abc.abstractmethod
    def subscribe(self, key_expr: str) -> None:
        """Deliver samples whose key matches `key_expr` to `receive`."""

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        return True

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style match for the patterns used here: `*` stands for one key chunk."""
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a == "*" or a == b for a, b in zip(p, k))


class InProcessBus:
    """A shared medium for InProcessTransports in one process (unit tests only)."""

    def __init__(self):
        self.members: list[InProcessTransport] = []


class InProcessTransport(Transport):
    """Same interface as ZenohTransport, delivering within the process (unit tests only)."""

    def __init__(self, bus: InProcessBus, queue_size: int = 10000, queue_bytes: int = 64 << 20):
        super().__init__(queue_size, queue_bytes)
        self.bus, self.patterns = bus, []
        bus.members.append(self)

    def publish(self, key: str, payload: bytes) -> None:
        for member in self.bus.members:
            if any(_key_matches(p, key) for p in member.patterns):
                member._deliver(key, bytes(payload))

    def subscribe(self, key_expr: str) -> None:
        self.patterns.append(key_expr)

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        return any(any(_key_matches(p, key) for p in m.patterns) for m in self.bus.members)

    def close(self) -> None:
        if self in self.bus.members:
            self.bus.members.remove(self)


class ZenohTransport(Transport):
    """Zenoh session in peer mode with explicit endpoints (e.g. `tcp/127.0.0.1:7447`).

    Multicast scouting is off by default so that a deployment only talks to the endpoints it
    names; publishers are reliable and block rather than drop when the link is congested.
    """

    def __init__(self, listen: list[str] = (), connect: list[str] = (), mode: str = "peer",
                 multicast_scouting: bool = False, queue_size: int = 10000, queue_bytes: int = 64 << 20,
                 settings: dict | None = None):
        """settings: more zenoh configuration, path -> value (e.g. runtime.security's TLS,
        user/password and access-control entries)."""
        super().__init__(queue_size, queue_bytes)
        import zenoh

        self._zenoh = zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        for path, value in (settings or {}).items():
            conf.insert_json5(path, json.dumps(value))
        self.session = zenoh.open(conf)
        self._publishers: dict = {}
        self._subscribers: list = []

    def _publisher(self, key: str):
        if key not in self._publishers:
            z = self._zenoh
            self._publishers[key] = self.session.declare_publisher(
                key, congestion_control=z.CongestionControl.BLOCK, reliability=z.Reliability.RELIABLE)
        return self._publishers[key]

    def publish(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(bytes(payload))

    def subscribe(self, key_expr: str) -> None:
        def on_sample(sample):
            self._deliver(str(sample.key_expr), sample.payload.to_bytes())

        self._subscribers.append(self.session.declare_subscriber(key_expr, on_sample))

    def wait_for_subscribers(self, key: str, timeout: float) -> bool:
        """Block until a subscriber somewhere matches `key` (or the timeout passes), so that a
        node's first frames are not published into the void before the backend connected."""
        pub = self._publisher(key)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pub.matching_status.matching:
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._subscribers, self._publishers = [], {}
        if not self.session.is_closed():
            self.session.close()

