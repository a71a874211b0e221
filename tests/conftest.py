"""Shared fixtures: tiny real keypoint datasets rendered with pyrender (OSMesa, CPU).

`tiny_coco` renders the BEHAVE sample chair at random poses onto random backgrounds, projects
its keypoints and writes a COCO keypoints set in the generator's layout:
DIR/images/<split>/NNNNNNNN.jpg, DIR/annotations/<split>.json, DIR/masks/<split>/NNNNNNNN.png.
`tiny_table_coco` does the same with a rectangular (yaw2) table of the catalogue, labelled by
the spec's symmetry rule as the generator labels it.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from sample_paths import SAMPLE_CHAIR as SAMPLE_OBJECT  # noqa: E402
SAMPLE_TABLE = Path(__file__).resolve().parent.parent / "assets" / "objects" / "table_rectangular_0000"
WIDTH, HEIGHT = 128, 96
FOCAL = 110.0


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_cam with OpenCV axes, camera at `eye` looking at `target`, world +z up."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def _background(rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 smooth random colours with some noise."""
    small = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    bg = cv2.resize(small, (WIDTH, HEIGHT), interpolation=cv2.INTER_CUBIC).astype(np.int16)
    bg += rng.integers(-12, 13, bg.shape, dtype=np.int16)
    return np.clip(bg, 0, 255).astype(np.uint8)


def render_coco_set(root: Path, split: str, count: int, seed: int, object_folder: Path = SAMPLE_OBJECT) -> Path:
    """Render `count` images of an object (the sample chair); returns the annotation file path."""
    import pyrender
    from pycocotools import mask as mask_utils

    from edgemap.geometry import canonical_label_index, invert_T, make_T, project, rotation_about_axis
    from edgemap.objects import load_object
    from edgemap.schema import class_schema, symmetry_order

    obj = load_object(object_folder)
    reach = float(np.ptp(obj.keypoints_canonical[:, :2], axis=0).max())  # distance scales with the object
    schema = class_schema(obj.cls)
    rng = np.random.default_rng(seed)
    K = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1]])
    mesh = pyrender.Mesh.from_trimesh(obj.mesh, smooth=False)
    renderer = pyrender.OffscreenRenderer(WIDTH, HEIGHT)
    cv_to_gl = np.diag([1.0, -1.0, -1.0, 1.0])
    images, anns = [], []
    (root / "images" / split).mkdir(parents=True, exist_ok=True)
    (root / "masks" / split).mkdir(parents=True, exist_ok=True)
    try:
        for i in range(count):
            yaw = rng.uniform(-np.pi, np.pi)
            T_world_obj = rotation_about_axis([0, 0, 1], yaw) @ make_T(np.eye(3), [*rng.uniform(-0.15, 0.15, 2), 0])
            az, el, dist = rng.uniform(-np.pi, np.pi), rng.uniform(0.35, 0.8), rng.uniform(1.6, 2.4) * max(1.0, reach / 1.0)
            eye = dist * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
            T_cam_world = invert_T(_look_at(eye, np.array([0.0, 0.0, 0.4])))
            T_cam_mesh = T_cam_world @ T_world_obj @ obj.T_canonical_mesh
            # The spec's symmetry rule: the equivalent labelling whose +x faces the camera most.
            syms = obj.symmetry_transforms()
            k = canonical_label_index(T_world_obj @ obj.T_canonical_mesh, syms, obj.forward_mesh(), eye,
                                      np.array([0.0, 0.0, 1.0]))
            label_kp = obj.keypoints[schema.yaw_permutation(k * 4 // symmetry_order(obj.symmetry))]
            T_cam_label = T_cam_mesh @ syms[k]
            scene = pyrender.Scene(ambient_light=[0.35, 0.35, 0.35], bg_color=[0, 0, 0, 0])
            scene.add(mesh, pose=T_cam_mesh)
            scene.add(pyrender.IntrinsicsCamera(FOCAL, FOCAL, K[0, 2], K[1, 2], znear=0.05, zfar=20), pose=cv_to_gl)
            scene.add(pyrender.DirectionalLight(intensity=3.0), pose=cv_to_gl @ rotation_about_axis([1, 0, 0], 0.6))
            color, depth = renderer.render(scene, flags=pyrender.RenderFlags.RGBA)
            mask = depth > 0
            tint = rng.uniform(0.5, 1.2, 3)
            obj_rgb = np.clip(color[..., :3] * tint, 0, 255).astype(np.uint8)
            image = np.where(mask[..., None], obj_rgb, _background(rng))
            name = f"{i:08d}"
            cv2.imwrite(str(root / "images" / split / f"{name}.jpg"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(root / "masks" / split / f"{name}.png"), mask.astype(np.uint16))
            uv, z = project(K, T_cam_mesh, label_kp)
            kps = []
            for (u, v), zz in zip(uv, z):
                ui, vi = int(round(u)), int(round(v))
                if not (0 <= u <= WIDTH - 1 and 0 <= v <= HEIGHT - 1 and zz > 0):
                    kps += [0.0, 0.0, 0]
                    continue
                seen = depth[vi, ui] > 0 and abs(depth[vi, ui] - zz) < 0.04
                kps += [float(u), float(v), 2 if seen else 1]
            ys, xs = np.nonzero(mask)
            bbox = [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
            rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
            rle["counts"] = rle["counts"].decode()
            images.append({"id": i + 1, "file_name": f"{name}.jpg", "width": WIDTH, "height": HEIGHT, "K": K.tolist(),
                           "T_world_cam": invert_T(T_cam_world).reshape(-1).tolist()})
            anns.append({"id": i + 1, "image_id": i + 1, "category_id": schema.category_id, "bbox": bbox,
                         "keypoints": kps, "num_keypoints": int(sum(v > 0 for v in kps[2::3])),
                         "area": float(mask.sum()), "segmentation": rle, "iscrowd": 0,
                         "instance_id": 1, "T_cam_object": T_cam_label.reshape(-1).tolist()
                         if obj.symmetry != "none" else (T_cam_world @ T_world_obj).reshape(-1).tolist(),
                         "symmetry_index": int(k), "symmetry": obj.symmetry,
                         "keypoints_3d": (label_kp @ T_cam_mesh[:3, :3].T + T_cam_mesh[:3, 3]).reshape(-1).tolist()})
    finally:
        renderer.delete()
    ann_file = root / "annotations" / f"{split}.json"
    ann_file.parent.mkdir(parents=True, exist_ok=True)
    ann_file.write_text(json.dumps({"images": images, "annotations": anns,
                                    "categories": [schema.coco_category()]}))
    return ann_file


@pytest.fixture(scope="session")
def tiny_coco(tmp_path_factory) -> Path:
    """A rendered chair set: 16 train and 8 val images of 128x96. Returns the dataset root."""
    root = tmp_path_factory.mktemp("tiny_coco")
    render_coco_set(root, "train", 16, seed=1)
    render_coco_set(root, "val", 8, seed=2)
    return root


@pytest.fixture(scope="session")
def tiny_table_coco(tmp_path_factory) -> Path:
    """A rendered rectangular-table set (yaw2, rule labels): 12 train and 8 val images of 128x96."""
    root = tmp_path_factory.mktemp("tiny_table_coco")
    render_coco_set(root, "train", 12, seed=11, object_folder=SAMPLE_TABLE)
    render_coco_set(root, "val", 8, seed=12, object_folder=SAMPLE_TABLE)
    return root
