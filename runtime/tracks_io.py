"""Files the backend reads and writes: TRACKS.jsonl (docs/formats/tracks.md), the camera
calibration of a deployment, and the backend's state file for restarts.

TRACKS.jsonl: one JSON object per fused frame-set, in time order:
`{"stamp": 3.0, "frame": "t0003.000", "objects": [{"track_id": 1, "class": "chair",
"object": "chairwood", "T_world_object": [16 numbers, row-major], "views": 3}]}`.
Each line is written whole and flushed to disk before the next frame-set, so a crash leaves
complete lines only.

Calibration JSON: `{"sensors": [{"id": 0, "K": [[...]] (3x3), "width": W, "height": H,
"T_world_cam": [[...]] (4x4, camera -> world), "dist": [...] (optional)}]}`.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime.fileio import atomic_write_text


class CalibrationError(ValueError):
    pass


@dataclass
class Camera:
    sensor_id: int
    K: np.ndarray  # (3, 3)
    T_world_cam: np.ndarray  # (4, 4) camera -> world
    width: int = 0
    height: int = 0
    dist: np.ndarray | None = None

    def to_json(self) -> dict:
        d = dict(id=self.sensor_id, K=np.asarray(self.K).tolist(), width=self.width, height=self.height,
                 T_world_cam=np.asarray(self.T_world_cam).tolist())
        if self.dist is not None:
            d["dist"] = np.asarray(self.dist).tolist()
        return d


def _matrix(path, i, key, value, shape) -> np.ndarray:
    try:
        a = np.asarray(value, float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: sensors[{i}].{key}: must hold only numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise CalibrationError(f"{path}: sensors[{i}].{key}: must be a finite {shape} matrix, got shape {a.shape}")
    return a


def load_calibration(path: str | Path) -> dict[int, Camera]:
    """Calibration JSON -> {sensor id: Camera}; errors name the file and field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{path}: not valid JSON ({e})") from None
    sensors = data.get("sensors") if isinstance(data, dict) else None
    if not isinstance(sensors, list) or not sensors:
        raise CalibrationError(f"{path}: field 'sensors' must be a non-empty list")
    cams = {}
    for i, s in enumerate(sensors):
        if not isinstance(s, dict) or not isinstance(s.get("id"), int):
            raise CalibrationError(f"{path}: sensors[{i}].id: must be an integer")
        for key in ("K", "T_world_cam"):
            if key not in s:
                raise CalibrationError(f"{path}: sensors[{i}].{key}: missing")
        T = _matrix(path, i, "T_world_cam", s["T_world_cam"], (4, 4))
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise CalibrationError(f"{path}: sensors[{i}].T_world_cam: rotation part is not a rotation")
        dist = np.asarray(s["dist"], float) if s.get("dist") is not None else None
        cams[s["id"]] = Camera(s["id"], _matrix(path, i, "K", s["K"], (3, 3)), T, int(s.get("width", 0)),
                               int(s.get("height", 0)), dist)
    return cams


def save_calibration(cameras: dict[int, Camera], path: str | Path) -> Path:
    return atomic_write_text(path, json.dumps({"sensors": [c.to_json() for c in cameras.values()]}, indent=1))


class TracksWriter:
    """Appends TRACKS.jsonl lines; `append=True` continues a file after a backend restart."""

    def __init__(self, path: str | Path, append: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "a" if append else "w")

    def write(self, record: dict) -> None:
        self._f.write(json.dumps(record) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def track_record(stamp: float, frame: str, objects: list[dict]) -> dict:
    return {"stamp": round(float(stamp), 6), "frame": frame, "objects": objects}


def object_record(track_id: int, cls: str, name: str, T_world_object: np.ndarray, views: int) -> dict:
    return {"track_id": int(track_id), "class": cls, "object": name,
            "T_world_object": [float(v) for v in np.asarray(T_world_object).reshape(16)], "views": int(views)}


def read_tracks(path: str | Path) -> list[dict]:
    """TRACKS.jsonl -> list of records; T_world_object kept as given (16 numbers)."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: line {n}: not valid JSON ({e})") from None
    return out


def save_state(state: dict, path: str | Path) -> Path:
    return atomic_write_text(path, json.dumps(state))


def load_state(path: str | Path) -> dict | None:
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: backend state file is not valid JSON ({e}); delete it to start fresh") from None


class McapMessageLog:
    """The raw transport samples the backend received, to an MCAP file (the `mcap` package):
    one channel per key, message encodings `edgemap.frame_packet.v1` and
    `edgemap.segment_packet.v1` (layouts in runtime/transport.py), no schema; log time = receive
    time. Malformed samples are kept too: the log is for replays and post-mortems."""

    def __init__(self, path: str | Path):
        try:
            from mcap.writer import Writer
        except ImportError:
            raise RuntimeError("writing an MCAP message log needs the 'mcap' package (pip install mcap)") from None
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f)
        self._w.start(profile="", library="edgemap")
        self._channels: dict[str, int] = {}

    def write(self, key: str, payload: bytes, t_ns: int) -> None:
        if key not in self._channels:
            enc = "edgemap.segment_packet.v1" if key.endswith("/segments") else "edgemap.frame_packet.v1"
            self._channels[key] = self._w.register_channel(key, enc, 0)
        self._w.add_message(self._channels[key], t_ns, bytes(payload), t_ns)

    def close(self) -> None:
        if not self._f.closed:
            self._w.finish()
            self._f.close()


def read_mcap_messages(path: str | Path):
    """Yield (key, payload bytes, log time ns) from an MCAP message log, in log-time order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            yield channel.topic, message.data, message.log_time
