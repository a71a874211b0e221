"""Small real test data for the edge node tests: a box chair object folder and RGB-D frames
ray-cast with trimesh (true one-sided depth with self-occlusion), made in tmp_path."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

import onnx
from onnx import TensorProto, helper, numpy_helper

from edgemap import geometry
from edgemap.objects import load_object
from runtime.sources import Frame

SEAT_H, SEAT_HALF, BACK_TOP = 0.47, 0.225, 0.92


def chair_mesh() -> trimesh.Trimesh:
    """A chair of boxes in the canonical frame (+x forward, +y left, +z up, floor z = 0)."""
    parts = [trimesh.creation.box([0.45, 0.45, 0.04], geometry.make_T(np.eye(3), [0, 0, SEAT_H - 0.02]))]
    for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        parts.append(trimesh.creation.box([0.04, 0.04, 0.43], geometry.make_T(np.eye(3), [sx * 0.205, sy * 0.205, 0.215])))
    parts.append(trimesh.creation.box([0.04, 0.45, BACK_TOP - SEAT_H],
                                      geometry.make_T(np.eye(3), [-0.205, 0, (BACK_TOP + SEAT_H) / 2])))
    return trimesh.util.concatenate(parts)


def chair_keypoints() -> np.ndarray:
    s = SEAT_HALF
    return np.array([[s, s, SEAT_H], [s, -s, SEAT_H], [-s, -s, SEAT_H], [-s, s, SEAT_H],
                     [-0.205, s, BACK_TOP], [-0.205, -s, BACK_TOP]])


def make_chair_folder(folder: Path, name: str = "boxchair", T_mesh_canonical: np.ndarray | None = None):
    """Write an object folder; T_mesh_canonical moves the mesh out of the canonical frame
    (like dataset templates), with up and keypoints moved along. Returns the ObjectModel."""
    T = np.eye(4) if T_mesh_canonical is None else T_mesh_canonical
    folder.mkdir(parents=True, exist_ok=True)
    mesh = chair_mesh()
    mesh.apply_transform(T)
    mesh.export(folder / "mesh.ply")
    data = {"name": name, "class": "chair", "mesh": "mesh.ply", "up": (T[:3, :3] @ [0, 0, 1.0]).tolist(),
            "keypoints": geometry.transform_points(T, chair_keypoints()).tolist(), "symmetry": "none",
            "source": "tests/edge_helpers.py"}
    (folder / "object.json").write_text(json.dumps(data))
    return load_object(folder)


def look_at(eye, target) -> np.ndarray:
    """(4, 4) T_world_cam of an OpenCV camera at eye looking at target, world +z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return geometry.make_T(np.column_stack([x, y, z]), eye)


def intrinsics(w: int, h: int, fov_deg: float = 60.0) -> np.ndarray:
    f = w / 2 / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])


def render(meshes: list[trimesh.Trimesh], K: np.ndarray, T_world_cam: np.ndarray, w: int, h: int,
           floor: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast world-frame meshes: (H, W) depth in metres (0 = nothing) and (H, W) ids
    (index into meshes, -1 = floor or nothing). The floor is the plane z = 0."""
    scene = list(meshes)
    if floor:
        scene.append(trimesh.creation.box([20, 20, 0.01], geometry.make_T(np.eye(3), [0, 0, -0.005])))
    face_owner = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(scene)])
    face_owner[face_owner == len(meshes)] = -1
    merged = trimesh.util.concatenate(scene)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1).reshape(-1, 3)
    dirs = rays_c @ T_world_cam[:3, :3].T
    origins = np.repeat(T_world_cam[:3, 3][None], len(dirs), 0)
    locs, ray_idx, tri = trimesh.ray.ray_triangle.RayMeshIntersector(merged).intersects_location(
        origins, dirs, multiple_hits=False)
    depth = np.zeros(w * h)
    ids = np.full(w * h, -1)
    pc = geometry.transform_points(geometry.invert_T(T_world_cam), locs)
    depth[ray_idx] = pc[:, 2]
    ids[ray_idx] = face_owner[tri]
    return depth.reshape(h, w).astype(np.float32), ids.reshape(h, w)


def posed(model, T_world_object) -> trimesh.Trimesh:
    m = model.mesh.copy()
    m.apply_transform(T_world_object)
    return m


def scene_frame(models_poses, w=160, h=120, eye=(2.2, 0.4, 1.5), target=(0, 0, 0.4), sensor_id=0):
    """A Frame of the models at their world poses with instance masks and colours by id."""
    K = intrinsics(w, h)
    T_wc = look_at(eye, target)
    depth, ids = render([posed(m, T) for m, T in models_poses], K, T_wc, w, h)
    color = np.full((h, w, 3), 40, np.uint8)
    color[ids >= 0] = (220, 30, 30)
    inst = np.where(ids >= 0, ids + 1, 0).astype(np.uint16)
    return Frame(sensor_id, 1.0, color, depth, K, np.zeros(5), T_wc, 0, "t0001.000",
                 instance_mask=inst, floor_world=np.array([0, 0, 1.0, 0.0])), ids


def write_keypoint_onnx(path, k=6, w=64, h=64):
    """Average-pool by 4, then a 1x1 convolution: heatmap j responds to colour j (a tiny
    network with the layout of the exported keypoint models)."""
    colours = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1]], np.float32)[:k]
    weight = (2 * colours - 1).reshape(k, 3, 1, 1).astype(np.float32)
    nodes = [helper.make_node("AveragePool", ["input"], ["pooled"], kernel_shape=[4, 4], strides=[4, 4]),
             helper.make_node("Conv", ["pooled", "W"], ["raw"]),
             helper.make_node("Relu", ["raw"], ["heatmaps"])]
    graph = helper.make_graph(nodes, "kp", [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, h, w])],
                              [helper.make_tensor_value_info("heatmaps", TensorProto.FLOAT, ["N", k, h // 4, w // 4])],
                              [numpy_helper.from_array(weight, "W")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    card = {"class": "chair", "keypoint_names": [f"k{i}" for i in range(k)], "input_width": w, "input_height": h,
            "color_order": "RGB", "mean": [0, 0, 0], "std": [1, 1, 1], "crop": {"padding": 1.0},
            "output": {"type": "heatmaps", "stride": 4}, "precision": "fp32"}
    path.with_suffix(".json").write_text(json.dumps(card))
    return colours


def write_turn_onnx(path, turn: int, size: int = 64, cls: str = "chair"):
    """A turn model (runtime.edge.orientation's layout) that gives every box quarter turn `turn`:
    the crop's mean colour times zero plus a bias that favours `turn`."""
    bias = np.zeros(4, np.float32)
    bias[turn] = 10.0
    nodes = [helper.make_node("ReduceMean", ["input"], ["mean"], axes=[2, 3], keepdims=0),
             helper.make_node("MatMul", ["mean", "W"], ["zero"]),
             helper.make_node("Add", ["zero", "B"], ["logits"])]
    graph = helper.make_graph(nodes, "turn", [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, size, size])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 4])],
                              [numpy_helper.from_array(np.zeros((3, 4), np.float32), "W"),
                               numpy_helper.from_array(bias, "B")])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    card = {"type": "turn", "class": cls, "input_width": size, "input_height": size, "color_order": "RGB",
            "mean": [0, 0, 0], "std": [1, 1, 1], "crop": {"padding": 1.25}, "min_prob": 0.5}
    path.with_suffix(".json").write_text(json.dumps(card))


def draw_keypoint_blobs(image: np.ndarray, uv: np.ndarray, colours: np.ndarray, sigma: float = 3.0) -> np.ndarray:
    """Paint keypoint j as a Gaussian blob of colour j (what the tiny network detects)."""
    h, w = image.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    out = image.copy()
    for (x, y), c in zip(uv, colours):
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma ** 2))
        out = np.maximum(out, (blob[..., None] * c * 255).astype(np.uint8))
    return out
