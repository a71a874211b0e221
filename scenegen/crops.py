"""The crop mode's views (no bpy): for each target object a scene camera sees, the same camera
zoomed onto the object, so Blender renders only the region the keypoint network trains on, at
the resolution it sees.

A view keeps the camera's pose and changes only its intrinsics: the object's region of the
camera's image (the projected box of the whole mesh, widened by `crops.margin` and to the crop's
aspect) is mapped onto a `crops.width` x `crops.height` image, or a smaller one where that
would enlarge the camera's pixels more than `crops.max_zoom` times. The rays are those of the whole
frame's pixels in that region, so a crop looks like the edge node's crop of a whole frame, only
sharper; the principal point moves with the region and may lie outside the crop.

    views = crop_views(scene, frame, camera_index, models, cfg["crops"])
    views[0] = {"instance_id", "K" (3,3), "width", "height", "frame_box" [x, y, w, h]}
"""
from __future__ import annotations

import numpy as np

from edgemap.geometry import invert_T, transform_points
from edgemap.objects import ObjectModel
from scenegen.scene import TARGET_ID0, Scene

NEAR_M = 0.05  # an object with mesh points nearer than this to the camera plane gets no view


def mesh_box(model: ObjectModel, T_world_object: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray):
    """[x0, y0, x1, y1] (pixel edges) of the whole mesh projected by the camera, occluders
    ignored; None when part of it is near or behind the camera plane."""
    p = transform_points(T_cam_world @ T_world_object, np.asarray(model.mesh.vertices, float))
    if p[:, 2].min() < NEAR_M:
        return None
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return np.array([u.min() - 0.5, v.min() - 0.5, u.max() + 0.5, v.max() + 0.5])


def region(box: np.ndarray, width: int, height: int, margin: float) -> np.ndarray:
    """[x0, y0, x1, y1]: `box` widened by `margin` about its centre, then to the aspect
    width / height (the shorter side grows), as edgemap.topdown.box_center_size fits a box."""
    c = (box[:2] + box[2:]) / 2
    w, h = max(box[2] - box[0], 1.0), max(box[3] - box[1], 1.0)
    aspect = width / height
    if w / h > aspect:
        h = w / aspect
    else:
        w = h * aspect
    half = np.array([w, h]) * margin / 2
    return np.concatenate([c - half, c + half])


def capped(reg: np.ndarray, width: int, height: int, max_zoom) -> tuple[np.ndarray, int, int]:
    """(region, width, height) of the crop: width x height, unless that enlarges the camera's
    pixels more than `max_zoom` times (null: no cap); then the region at max_zoom, its size
    rounded to whole pixels and its height refitted about the centre so pixels stay square."""
    rw = reg[2] - reg[0]
    if max_zoom is None or width / rw <= float(max_zoom):
        return reg, width, height
    w = max(1, int(round(rw * float(max_zoom))))
    h = max(1, int(round(w * height / width)))
    cy, half = (reg[1] + reg[3]) / 2, h * rw / w / 2
    return np.array([reg[0], cy - half, reg[2], cy + half]), w, h


def zoom_intrinsics(K: np.ndarray, reg: np.ndarray, width: int, height: int) -> np.ndarray:
    """K of the image that shows region `reg` (pixel edges of K's image) on width x height
    pixels: u' = (u - x0) * s - 0.5 with s = width / region width (pixel centres at integers)."""
    s = width / (reg[2] - reg[0])
    Kz = np.array(K, float)
    Kz[0, 0], Kz[1, 1] = K[0, 0] * s, K[1, 1] * s
    Kz[0, 2] = (K[0, 2] + 0.5 - reg[0]) * s - 0.5
    Kz[1, 2] = (K[1, 2] + 0.5 - reg[1]) * s - 0.5
    return Kz


def crop_views(scene: Scene, frame: int, camera_index: int, models: dict, cfg: dict) -> list[dict]:
    """One view per target whose whole-mesh box has its centre inside the camera's image and is
    at least `min_frame_px` tall or wide there (`cfg`: the `crops` section of
    configs/dataset.yaml). Occlusion is not known before rendering: a view of a hidden object
    yields an image without an annotation, and the benchmark counts it as spent."""
    cam = scene.cameras[camera_index]
    K, T_cam_world = cam.K_np, invert_T(cam.T_np)
    W, H = int(cfg["width"]), int(cfg["height"])
    views = []
    for it in scene.targets():
        box = mesh_box(models[it.shape["folder"]], it.pose(frame), K, T_cam_world)
        if box is None:
            continue
        cx, cy = (box[:2] + box[2:]) / 2
        if not (0 <= cx < cam.width and 0 <= cy < cam.height):
            continue
        if max(box[2] - box[0], box[3] - box[1]) < float(cfg["min_frame_px"]):
            continue
        reg, w, h = capped(region(box, W, H, float(cfg["margin"])), W, H, cfg.get("max_zoom"))
        views.append({"instance_id": it.instance_id, "K": zoom_intrinsics(K, reg, w, h), "width": w, "height": h,
                      "frame_box": [round(float(reg[0]), 3), round(float(reg[1]), 3),
                                    round(float(reg[2] - reg[0]), 3), round(float(reg[3] - reg[1]), 3)]})
    return views


def max_views(scene_cfg: dict) -> int:
    """Views a camera of one frame can have at most: one per target (the id stride per view)."""
    return int(scene_cfg["targets"][1])


def view_slot(instance_id: int) -> int:
    return int(instance_id) - TARGET_ID0
