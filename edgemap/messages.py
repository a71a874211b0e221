"""Messages from the edge sensors to the backend: small dataclasses with pure encode/decode.

ObjectMessage is exactly 84 bytes (the paper's budget), little-endian:

| bytes | field | type |
|---|---|---|
| 0 | magic 0xB0 | u8 |
| 1 | format version | u8 |
| 2 | class id (schema.CATEGORY_IDS) | u8 |
| 3 | detection index within the frame | u8 |
| 4-5 | sensor id | u16 |
| 6-7 | frame sequence number (wraps) | u16 |
| 8-11 | object model id: CRC-32 of the object name | u32 |
| 12-19 | stamp, seconds | f64 |
| 20-31 | position in the camera frame, m | 3 x f32 |
| 32-47 | orientation quaternion x, y, z, w (camera frame) | 4 x f32 |
| 48-51 | association distance, m | f32 |
| 52-75 | segment point covariance xx xy xz yy yz zz, m^2, camera frame | 6 x f32 |
| 76-77 | keypoint confidence | f16 |
| 78-79 | number of segment points | u16 |
| 80-83 | CRC-32 of bytes 0-79 | u32 |

`decode_object_messages` decodes a run of them at once into a numpy structured array
(`OBJECT_DTYPE`, the same 84-byte layout) with the same checks as `ObjectMessage.decode`.

SegmentMessage carries an object's segment points on their own key: centroid as 3 x f32,
then each point as 3 x i16 millimetre offsets from it (6 bytes a point, +-32 m range).
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

MAGIC = 0xB0
VERSION = 1
SEGMENT_MAGIC = 0xB1

_OBJECT = struct.Struct("<BBBBHHId3f4ff6feH")
_CRC = struct.Struct("<I")
OBJECT_MESSAGE_SIZE = _OBJECT.size + _CRC.size
assert OBJECT_MESSAGE_SIZE == 84, OBJECT_MESSAGE_SIZE

_SEGMENT_HEAD = struct.Struct("<BBBBHHdI3f")

# The table above as a numpy structured dtype (packed, little-endian): a received run of
# messages is read in place, without one Python object per message.
OBJECT_DTYPE = np.dtype([("magic", "u1"), ("version", "u1"), ("class_id", "u1"), ("detection", "u1"),
                         ("sensor_id", "<u2"), ("seq", "<u2"), ("object_id", "<u4"), ("stamp", "<f8"),
                         ("position", "<f4", (3,)), ("quaternion", "<f4", (4,)), ("assoc_distance", "<f4"),
                         ("covariance", "<f4", (6,)), ("confidence", "<f2"), ("num_points", "<u2"), ("crc", "<u4")])
assert OBJECT_DTYPE.itemsize == OBJECT_MESSAGE_SIZE


class MessageError(ValueError):
    """Bytes that are not a valid message; says which field is wrong."""


def object_id(name: str) -> int:
    """The u32 id of an object model name that messages carry instead of the string."""
    return zlib.crc32(name.encode("utf-8"))


@dataclass
class ObjectMessage:
    sensor_id: int
    seq: int
    stamp: float
    class_id: int
    object_id: int
    position: np.ndarray  # (3,) camera frame, m
    quaternion: np.ndarray  # (4,) x, y, z, w, camera frame
    assoc_distance: float
    covariance: np.ndarray  # (3, 3) camera frame, m^2
    confidence: float = 1.0
    num_points: int = 0
    detection: int = 0

    def encode(self) -> bytes:
        c = np.asarray(self.covariance, float)
        body = _OBJECT.pack(
            MAGIC, VERSION, self.class_id, self.detection, self.sensor_id, self.seq & 0xFFFF,
            self.object_id, self.stamp, *np.asarray(self.position, float),
            *np.asarray(self.quaternion, float), self.assoc_distance,
            c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2],
            self.confidence, min(self.num_points, 0xFFFF))
        return body + _CRC.pack(zlib.crc32(body))

    @classmethod
    def decode(cls, data: bytes) -> "ObjectMessage":
        if len(data) != OBJECT_MESSAGE_SIZE:
            raise MessageError(f"object message: length {len(data)} bytes, expected {OBJECT_MESSAGE_SIZE}")
        body, (crc,) = data[:-4], _CRC.unpack(data[-4:])
        v = _OBJECT.unpack(body)
        if v[0] != MAGIC:
            raise MessageError(f"object message: field 'magic' is {v[0]:#x}, expected {MAGIC:#x}")
        if v[1] != VERSION:
            raise MessageError(f"object message: field 'version' is {v[1]}, this backend reads {VERSION}")
        if zlib.crc32(body) != crc:
            raise MessageError("object message: field 'crc' does not match the content (corrupted bytes)")
        (_, _, class_id, det, sensor, seq, oid, stamp, px, py, pz, qx, qy, qz, qw, dist,
         cxx, cxy, cxz, cyy, cyz, czz, conf, npts) = v
        q = np.array([qx, qy, qz, qw])
        values = np.array([stamp, px, py, pz, dist, cxx, cyy, czz, *q])
        if not np.all(np.isfinite(values)):
            raise MessageError("object message: a pose, distance or covariance field is not finite")
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise MessageError(f"object message: field 'quaternion' has norm {np.linalg.norm(q):.4f}, expected 1")
        cov = np.array([[cxx, cxy, cxz], [cxy, cyy, cyz], [cxz, cyz, czz]])
        return cls(sensor, seq, stamp, class_id, oid, np.array([px, py, pz]), q, dist, cov,
                   float(conf), npts, det)


@lru_cache(maxsize=1024)
def _crc_of_valid_run(n: int) -> int:
    """CRC-32 of n concatenated valid messages. The CRC-32 of a message followed by its own
    CRC is a constant (the residue), and the CRC of a concatenation depends only on the
    parts' CRCs and lengths (zlib's crc32_combine), so this depends on n alone."""
    body = bytes(OBJECT_MESSAGE_SIZE - 4)
    return zlib.crc32((body + _CRC.pack(zlib.crc32(body))) * n)


def _crc_ok(data, crc: np.ndarray) -> np.ndarray | bool:
    """Whether each message's CRC (`crc`, (n,)) matches its bytes 0-79: True when all do. One
    zlib pass over the whole run settles the usual case (every message intact); only a run
    that fails it is checked message by message."""
    n = len(crc)
    if zlib.crc32(data) == _crc_of_valid_run(n):
        return True
    mv, step = memoryview(data), OBJECT_MESSAGE_SIZE
    return np.fromiter((zlib.crc32(mv[i:i + step - 4]) for i in range(0, n * step, step)), np.uint32, n) == crc


# Columns of a message's 4-byte words 5-18 (float32: position, quaternion, distance,
# covariance) that ObjectMessage.decode requires finite: all but the covariance's off-diagonal.
_FINITE_COLUMNS = [0, 1, 2, 3, 4, 5, 6, 7, 8, 11, 13]


_NORM2_INSIDE = ((1 - 1e-3) ** 2 + 1e-9, (1 + 1e-3) ** 2 - 1e-9)  # |q|^2 here: |q| within 1e-3 of 1, surely


def _all_valid(data: bytes, words: np.ndarray, sensor_id: int | None) -> bool:
    """The usual run, told with a few whole-run reductions: every check passes for every
    message. False also where it cannot tell at once (a huge but finite value, a norm at the
    tolerance): the caller then checks message by message."""
    n = len(words)
    step = OBJECT_MESSAGE_SIZE
    if n == 0:
        return True
    if data[0::step] != bytes([MAGIC]) * n or data[1::step] != bytes([VERSION]) * n:
        return False
    if sensor_id is not None and (data[4::step] != bytes([sensor_id & 0xFF]) * n
                                  or data[5::step] != bytes([(sensor_id >> 8) & 0xFF]) * n):
        return False
    if zlib.crc32(data) != _crc_of_valid_run(n):
        return False
    floats = words[:, 5:19].view("<f4")
    # A sum in float64 of float32 values cannot overflow: it is finite iff every value is.
    if not (math.isfinite(floats.sum(dtype=np.float64)) and math.isfinite(words[:, 3:5].view("<f8").sum())):
        return False
    q = floats[:, 3:7].astype(np.float64)
    n2 = np.einsum("ij,ij->i", q, q)
    return bool(_NORM2_INSIDE[0] <= n2.min() and n2.max() <= _NORM2_INSIDE[1])


def decode_object_messages(data, sensor_id: int | None = None) -> tuple[np.ndarray, int, MessageError | None]:
    """A run of n 84-byte object messages (bytes) -> (the valid ones as OBJECT_DTYPE records, in
    order; how many were invalid; the error of the first invalid one or None). The checks are
    ObjectMessage.decode's (magic, version, CRC, finite pose, distance and covariance diagonal,
    unit quaternion), and with `sensor_id` each message must name that sensor. The checks run
    on the 4-byte words of all messages at once."""
    if len(data) % OBJECT_MESSAGE_SIZE:
        raise MessageError(f"object messages: length {len(data)} bytes is not a multiple of {OBJECT_MESSAGE_SIZE}")
    words = np.frombuffer(data, "<u4").reshape(-1, OBJECT_MESSAGE_SIZE // 4)
    if _all_valid(data, words, sensor_id):
        return np.frombuffer(data, OBJECT_DTYPE), 0, None
    ok = (words[:, 0] & 0xFFFF) == (MAGIC | VERSION << 8)
    if sensor_id is not None:
        ok &= (words[:, 1] & 0xFFFF) == sensor_id
    ok &= _crc_ok(data, words[:, 20])
    floats = words[:, 5:19].view("<f4")
    stamp = words[:, 3:5].view("<f8")[:, 0]
    if not (np.isfinite(floats).all() and np.isfinite(stamp).all()):
        ok &= np.isfinite(floats[:, _FINITE_COLUMNS]).all(axis=1) & np.isfinite(stamp)
    q = floats[:, 3:7].astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        ok &= np.abs(np.sqrt(np.einsum("ij,ij->i", q, q)) - 1.0) <= 1e-3
    rec = np.frombuffer(data, OBJECT_DTYPE)
    if ok.all():
        return rec, 0, None
    bad = np.flatnonzero(~ok)
    i = int(bad[0]) * OBJECT_MESSAGE_SIZE
    try:
        msg = ObjectMessage.decode(bytes(data[i:i + OBJECT_MESSAGE_SIZE]))
        first = MessageError(f"a message of sensor {msg.sensor_id} inside a frame of sensor {sensor_id}")
    except MessageError as e:
        first = e
    return rec[ok], len(bad), first


def object_records(messages) -> np.ndarray:
    """OBJECT_DTYPE records of `messages`: already records (returned as they are), or
    ObjectMessage objects (encoded)."""
    if isinstance(messages, np.ndarray):
        return messages
    return np.frombuffer(b"".join(m.encode() for m in messages), OBJECT_DTYPE)


@dataclass
class SegmentMessage:
    sensor_id: int
    seq: int
    stamp: float
    detection: int
    points: np.ndarray  # (N, 3) camera frame, m

    def encode(self) -> bytes:
        pts = np.asarray(self.points, np.float64).reshape(-1, 3)
        centroid = pts.mean(0) if len(pts) else np.zeros(3)
        offsets = np.clip(np.round((pts - centroid) * 1000.0), -32768, 32767).astype("<i2")
        head = _SEGMENT_HEAD.pack(SEGMENT_MAGIC, VERSION, self.detection, 0, self.sensor_id,
                                  self.seq & 0xFFFF, self.stamp, len(pts), *centroid)
        body = head + offsets.tobytes()
        return body + _CRC.pack(zlib.crc32(body))

    @classmethod
    def decode(cls, data: bytes) -> "SegmentMessage":
        if len(data) < _SEGMENT_HEAD.size + 4:
            raise MessageError(f"segment message: length {len(data)} bytes is shorter than its header")
        body, (crc,) = data[:-4], _CRC.unpack(data[-4:])
        magic, version, det, _, sensor, seq, stamp, n, cx, cy, cz = _SEGMENT_HEAD.unpack_from(body)
        if magic != SEGMENT_MAGIC:
            raise MessageError(f"segment message: field 'magic' is {magic:#x}, expected {SEGMENT_MAGIC:#x}")
        if version != VERSION:
            raise MessageError(f"segment message: field 'version' is {version}, this backend reads {VERSION}")
        if len(body) != _SEGMENT_HEAD.size + 6 * n:
            raise MessageError(f"segment message: field 'count' says {n} points but {len(body)} bytes came")
        if zlib.crc32(body) != crc:
            raise MessageError("segment message: field 'crc' does not match the content (corrupted bytes)")
        offsets = np.frombuffer(body, "<i2", offset=_SEGMENT_HEAD.size).reshape(n, 3)
        return cls(sensor, seq, stamp, det, offsets / 1000.0 + np.array([cx, cy, cz]))
