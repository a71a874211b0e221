"""Small real inputs for the backend tests: box-shaped object folders, cameras around a room,
and the ObjectMessages a sensor would send for a known world pose."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from edgemap.geometry import invert_T, make_T
from edgemap.messages import ObjectMessage, object_id
from edgemap.objects import load_object
from edgemap.schema import CATEGORY_IDS
from edgemap.calibration import Camera


def make_table(folder: Path, name: str = "boxtable", size=(1.2, 0.8, 0.75)):
    """A box 'table' with its 8 keypoints on the box corners, symmetry yaw2."""
    lx, ly, h = size
    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=size)
    box.apply_translation([0, 0, h / 2])
    box.export(folder / "mesh.ply")
    quad = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [lx / 2, ly / 2]
    kps = [[x, y, h] for x, y in quad] + [[x, y, 0.0] for x, y in quad]
    _write(folder, name, "table", kps, "yaw2")
    return load_object(folder)


def make_chair(folder: Path, name: str = "boxchair"):
    """A box 'chair' (0.5 x 0.5 x 0.9): seat corners at half height, back on the -x side."""
    folder.mkdir(parents=True, exist_ok=True)
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.9))
    box.apply_translation([0, 0, 0.45])
    box.export(folder / "mesh.ply")
    quad = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * 0.25
    kps = [[x, y, 0.45] for x, y in quad] + [[-0.25, 0.25, 0.9], [-0.25, -0.25, 0.9]]
    _write(folder, name, "chair", kps, "none")
    return load_object(folder)


def _write(folder, name, cls, kps, symmetry):
    (folder / "object.json").write_text(json.dumps(dict(
        name=name, **{"class": cls}, mesh="mesh.ply", up=[0, 0, 1], keypoints=kps, symmetry=symmetry,
        source="test box")))


def ring_cameras(n: int, radius: float = 3.0, height: float = 1.5) -> dict[int, Camera]:
    """n cameras on a circle around the origin, looking at (0, 0, 0.5); world z up."""
    cams = {}
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = np.array([0, 0, 0.5]) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        cams[i] = Camera(i, K, make_T(np.stack([x, y, z], 1), c), 640, 480)
    return cams


def pose(x: float, y: float, yaw_deg: float = 0.0) -> np.ndarray:
    """(4, 4) world pose of an object standing on the floor at (x, y) with a yaw."""
    return make_T(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), [x, y, 0.0])


def message(model, cam: Camera, T_world_object: np.ndarray, seq: int, stamp: float, dist: float = 0.05,
            detection: int = 0, cov=None) -> ObjectMessage:
    """The message a sensor would send for an object at T_world_object."""
    T_cam = invert_T(cam.T_world_cam) @ T_world_object
    R = T_cam[:3, :3]
    cov_world = np.diag([0.04, 0.02, 0.05]) if cov is None else cov
    return ObjectMessage(cam.sensor_id, seq, stamp, CATEGORY_IDS[model.cls], object_id(model.name), T_cam[:3, 3],
                         Rotation.from_matrix(R).as_quat(), dist,
                         cam.T_world_cam[:3, :3].T @ cov_world @ cam.T_world_cam[:3, :3], 0.9, 100, detection)


def wait_for(cond, what: str, limit_s: float = 60.0, poll_s: float = 0.02) -> None:
    """Poll until cond() holds; fail naming `what` after limit_s (generous: loaded machines)."""
    deadline = time.monotonic() + limit_s
    while not cond():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(poll_s)
