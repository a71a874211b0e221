"""Camera calibration of a deployment: the cameras' intrinsics and poses in the world frame.

Calibration JSON (docs/formats/tracks.md): `{"sensors": [{"id": 0, "K": [[...]] (3x3), "width": W,
"height": H, "T_world_cam": [[...]] (4x4, camera -> world), "dist": [...] (optional)}]}`.
Errors name the file and the field.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgemap.fileio import atomic_write_text, json_numbers


class CalibrationError(ValueError):
    pass


@dataclass
class Camera:
    """One camera of the network, as calibration files, BEHAVE recordings and the runtime all
    hold it: intrinsics, extrinsics (camera -> world), image size, OpenCV distortion, and the
    per-pixel ray table where a BEHAVE recording carries one."""

    sensor_id: int
    K: np.ndarray  # (3, 3)
    T_world_cam: np.ndarray  # (4, 4) camera -> world
    width: int = 0
    height: int = 0
    dist: np.ndarray | None = None  # (D,) OpenCV distortion coefficients
    pointcloud_table: np.ndarray | None = None  # (H, W, 2) per-pixel rays at z = 1 (BEHAVE's ray table)

    def to_json(self) -> dict:
        d = dict(id=self.sensor_id, K=np.asarray(self.K).tolist(), width=self.width, height=self.height,
                 T_world_cam=np.asarray(self.T_world_cam).tolist())
        if self.dist is not None:
            d["dist"] = np.asarray(self.dist).tolist()
        return d


def _matrix(path, i, key, value, shape) -> np.ndarray:
    if not json_numbers(value):
        raise CalibrationError(f"{path}: sensors[{i}].{key}: must hold only JSON numbers")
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
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: not valid JSON ({e})") from None
    sensors = data.get("sensors") if isinstance(data, dict) else None
    if not isinstance(sensors, list) or not sensors:
        raise CalibrationError(f"{path}: field 'sensors' must be a non-empty list")
    cams = {}
    for i, s in enumerate(sensors):
        if not isinstance(s, dict) or not isinstance(s.get("id"), int) or isinstance(s.get("id"), bool):
            raise CalibrationError(f"{path}: sensors[{i}].id: must be an integer")
        for key in ("K", "T_world_cam"):
            if key not in s:
                raise CalibrationError(f"{path}: sensors[{i}].{key}: missing")
        T = _matrix(path, i, "T_world_cam", s["T_world_cam"], (4, 4))
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise CalibrationError(f"{path}: sensors[{i}].T_world_cam: rotation part is not a rotation")
        dist = None
        if s.get("dist") is not None:
            if not isinstance(s["dist"], list) or not s["dist"] or len(s["dist"]) > 14:
                raise CalibrationError(f"{path}: sensors[{i}].dist: must be a list of up to 14 numbers")
            dist = _matrix(path, i, "dist", s["dist"], (len(s["dist"]),))
        size = []
        for key in ("width", "height"):
            v = s.get(key, 0)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise CalibrationError(f"{path}: sensors[{i}].{key}: must be a non-negative integer")
            size.append(v)
        cams[s["id"]] = Camera(s["id"], _matrix(path, i, "K", s["K"], (3, 3)), T, size[0], size[1], dist)
    return cams


def save_calibration(cameras: dict[int, Camera], path: str | Path) -> Path:
    return atomic_write_text(path, json.dumps({"sensors": [c.to_json() for c in cameras.values()]}, indent=1))
