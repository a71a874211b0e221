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

SegmentMessage carries an object's segment points on their own key: centroid as 3 x f32,
then each point as 3 x i16 millimetre offsets from it (6 bytes a point, +-32 m range).
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

MAGIC = 0xB0
VERSION = 1
SEGMENT_MAGIC = 0xB1

_OBJECT = struct.Struct("<BBBBHHId3f4ff6feH")
_CRC = struct.Struct("<I")
OBJECT_MESSAGE_SIZE = _OBJECT.size + _CRC.size
assert OBJECT_MESSAGE_SIZE == 84, OBJECT_MESSAGE_SIZE

_SEGMENT_HEAD = struct.Struct("<BBBBHHdI3f")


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
