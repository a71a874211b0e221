"""Keypoint labels for the target objects of one rendered image (no bpy).

For each target: pose the model's keypoints with T_world_object, apply the spec's symmetry
labelling rule (tables), project with the camera, set COCO visibility flags from the rendered
depth and instance layers, and take bbox, area and an RLE mask from the visible instance mask.
"""
from __future__ import annotations

import numpy as np
from pycocotools import mask as mask_utils

from edgemap.geometry import canonical_label_index, invert_T, project, transform_points
from edgemap.objects import ObjectModel
from edgemap.schema import class_schema, symmetry_order
from scenegen.scene import Scene

UP_WORLD = np.array([0.0, 0.0, 1.0])
REF_PIXELS = 640 * 480


def labelled_pose(model: ObjectModel, T_world_object: np.ndarray, cam_position: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """The spec's symmetry rule: the equivalent pose T @ S_k whose +x points most toward the
    camera, with its keypoints relabelled by the schema's yaw permutation.

    Returns (T_world_object_labelled (4,4), keypoints_world (K,3) in label order, k).
    """
    syms = model.symmetry_transforms()
    k = canonical_label_index(T_world_object, syms, model.forward_mesh(), cam_position, UP_WORLD)
    T_lab = T_world_object @ syms[k]
    # S_k turns the object by k * 360/n degrees about up; the schema's yaw permutation says
    # where each label of T @ S_k sits under T. Using the model's own keypoints (not S_k
    # applied to them) keeps every label exactly on the mesh where it is not quite symmetric.
    quarter = (4 // symmetry_order(model.symmetry)) * k
    perm = class_schema(model.cls).yaw_permutation(quarter)
    kp_world = transform_points(T_world_object, model.keypoints[perm])
    return T_lab, kp_world, int(k)


def depth_tolerance(z: np.ndarray, focal_px: float, cfg: dict) -> np.ndarray:
    """Allowed gap (m) between a keypoint and the rendered surface near it: a fixed part for
    keypoints that sit up to 1 cm off the mesh, plus a few pixel footprints (z / f each),
    because the pixels next to a corner see surface that is nearer or farther by up to a
    footprint per pixel, more where the surface is seen at a grazing angle."""
    return cfg["depth_tolerance_m"] + cfg["depth_tolerance_px"] * np.abs(z) / focal_px


def visibility(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, instance: np.ndarray, own_id: int,
               depth_tol, radius: int) -> np.ndarray:
    """COCO flags (K,) for projected keypoints uv (K,2) at camera depths z (K,).

    v=0 outside the image or behind the camera; v=2 if some pixel within `radius` of the
    keypoint belongs to the object itself and the rendered surface there is not more than
    `depth_tol` (scalar or (K,)) in front of the keypoint; otherwise v=1 (occluded by itself or anything else).
    """
    h, w = depth.shape
    v = np.zeros(len(uv), np.int32)
    tol = np.broadcast_to(np.asarray(depth_tol, float), (len(uv),))
    for i, ((x, y), zi) in enumerate(zip(uv, z)):
        if not (zi > 0 and np.isfinite(x) and np.isfinite(y) and -0.5 <= x < w - 0.5 and -0.5 <= y < h - 0.5):
            continue
        c, r = int(round(x)), int(round(y))
        sl = np.s_[max(r - radius, 0):r + radius + 1, max(c - radius, 0):c + radius + 1]
        own = instance[sl] == own_id
        seen = own & (depth[sl] >= zi - tol[i])
        v[i] = 2 if seen.any() else 1
    return v


def label_image(scene: Scene, frame: int, camera_index: int, layers: dict, models: dict, cfg: dict,
                only: int | None = None) -> list[dict]:
    """Annotations (COCO fields plus the generator's extras, ids not yet assigned) of every
    target object in one rendered image, or of the target with instance id `only`.
    `models`: object folder -> ObjectModel."""
    K, T_world_cam = layers["K"], layers["T_world_cam"]
    T_cam_world = invert_T(T_world_cam)
    depth, inst = layers["depth"], layers["instance"]
    h, w = depth.shape
    min_px = cfg["min_pixels"] * (h * w) / REF_PIXELS
    out = []
    for it in scene.targets():
        if only is not None and it.instance_id != only:
            continue
        model = models[it.shape["folder"]]
        T_lab, kp_world, k = labelled_pose(model, it.pose(frame), T_world_cam[:3, 3])
        uv, z = project(K, T_cam_world, kp_world)
        tol = depth_tolerance(z, K[0, 0], cfg)
        v = visibility(uv, z, depth, inst, it.instance_id, tol, int(cfg["mask_radius_px"]))
        m = inst == it.instance_id
        area = int(m.sum())
        if area < min_px or int((v > 0).sum()) < cfg["min_keypoints"]:
            continue
        out.append(annotation(model, m, uv, v, T_cam_world, T_lab, kp_world, k, it.instance_id, it.shape["folder"]))
    return out


def annotation(model: ObjectModel, own: np.ndarray, uv: np.ndarray, v: np.ndarray, T_cam_world: np.ndarray,
               T_lab: np.ndarray, kp_world: np.ndarray, symmetry_index: int, instance_id: int, folder: str) -> dict:
    """One annotation's fields (docs/dataset_format.md; ids not yet assigned): the visible mask
    `own`, 2D keypoints uv (K, 2) with flags v, the labelled pose T_lab and its world keypoints."""
    ys, xs = np.nonzero(own)
    bbox = [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
    rle = mask_utils.encode(np.asfortranarray(own.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode("ascii")
    kps = np.zeros((len(v), 3))
    kps[v > 0, :2] = uv[v > 0]
    kps[:, 2] = v
    return {
        "category_id": class_schema(model.cls).category_id,
        "bbox": bbox,
        "area": float(own.sum()),
        "segmentation": rle,
        "iscrowd": 0,
        "keypoints": [round(float(a), 3) for a in kps.ravel()],
        "num_keypoints": int((v > 0).sum()),
        "object": model.name,
        "object_folder": folder,
        "instance_id": int(instance_id),
        "symmetry_index": int(symmetry_index),
        "T_cam_object": [round(float(a), 7) for a in (T_cam_world @ T_lab).ravel()],
        "keypoints_3d": [round(float(a), 6) for a in transform_points(T_cam_world, kp_world).ravel()],
    }
