"""The dataset format (docs/dataset_format.md), read and written in this one module.

    DIR/images/<split>/NNNNNNNN.jpg     RGB colour, JPEG
    DIR/depth/<split>/NNNNNNNN.png      uint16 planar depth in millimetres, 0 = no geometry
    DIR/masks/<split>/NNNNNNNN.png      uint16 instance ids (edgemap.masks id ranges)
    DIR/annotations/<split>.json        COCO keypoints (loads with pycocotools.coco.COCO)

NNNNNNNN is the image id. Ids follow from the scene index alone, so shards never collide:
image_id = scene_index * images_per_scene + frame * cameras + camera + 1 (the crop mode: one
slot per target in each camera's frame, `crop_image_id`), and annotation id = image_id * 1000 +
instance id of the target.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
import cv2  # noqa: E402

from edgemap import masks  # noqa: E402
from edgemap.fileio import atomic_write_bytes, atomic_write_text  # noqa: E402
from edgemap.schema import SCHEMA_VERSION, class_schema  # noqa: E402

FORMAT_VERSION = "1.0"
JPEG_QUALITY = 95
MAX_DEPTH_MM = 65535


class DatasetError(ValueError):
    pass


def image_id(scene_index: int, frame: int, camera: int, frames: int, cameras: int) -> int:
    return scene_index * frames * cameras + frame * cameras + camera + 1


def crop_image_id(scene_index: int, frame: int, camera: int, slot: int, frames: int, cameras: int,
                  slots: int) -> int:
    """The crop mode's image id: slot (target index) of a camera's frame, `slots` per frame."""
    return ((scene_index * frames + frame) * cameras + camera) * slots + slot + 1


def useful(ann: dict, min_keypoints: int, min_box_px: float) -> bool:
    """A useful crop, the rule the keypoint trainer keeps a sample by (training.data): at least
    `min_keypoints` keypoints with v > 0 and a box at least `min_box_px` wide and tall in its
    image."""
    return ann["num_keypoints"] >= min_keypoints and min(ann["bbox"][2], ann["bbox"][3]) >= min_box_px


def annotation_id(img_id: int, instance_id: int) -> int:
    return img_id * 1000 + instance_id


def stem(img_id: int) -> str:
    return f"{img_id:08d}"


def layer_paths(root: str | Path, split: str, img_id: int) -> dict[str, Path]:
    root = Path(root)
    s = stem(img_id)
    return {"rgb": root / "images" / split / f"{s}.jpg", "depth": root / "depth" / split / f"{s}.png",
            "mask": root / "masks" / split / f"{s}.png"}


def encode(ext: str, img: np.ndarray, params=()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise DatasetError(f"OpenCV could not encode a {img.shape} {img.dtype} image as {ext}")
    return buf.tobytes()


def write_layers(root, split: str, img_id: int, layers: dict) -> dict[str, Path]:
    """Write rgb (H,W,3) uint8, depth (H,W) float metres, instance (H,W) int atomically."""
    p = layer_paths(root, split, img_id)
    atomic_write_bytes(p["rgb"], encode(".jpg", layers["rgb"][..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]))
    mm = np.clip(np.rint(layers["depth"] * 1000.0), 0, MAX_DEPTH_MM).astype(np.uint16)
    atomic_write_bytes(p["depth"], encode(".png", mm))
    inst = layers["instance"]
    if inst.min() < 0 or inst.max() > 65535:
        raise DatasetError(f"instance ids outside uint16 in image {img_id}")
    atomic_write_bytes(p["mask"], encode(".png", inst.astype(np.uint16)))
    return p


def read_rgb(root, split: str, img_id: int) -> np.ndarray:
    path = layer_paths(root, split, img_id)["rgb"]
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: missing or not an image")
    return bgr[..., ::-1].copy()


def read_depth(root, split: str, img_id: int) -> np.ndarray:
    """(H, W) float32 metres, 0 = no geometry."""
    path = layer_paths(root, split, img_id)["depth"]
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.dtype != np.uint16:
        raise DatasetError(f"{path}: missing or not a uint16 PNG")
    return d.astype(np.float32) / 1000.0


def read_mask(root, split: str, img_id: int) -> np.ndarray:
    """(H, W) int32 instance ids."""
    path = layer_paths(root, split, img_id)["mask"]
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None or m.dtype != np.uint16:
        raise DatasetError(f"{path}: missing or not a uint16 PNG")
    return m.astype(np.int32)


def image_entry(img_id: int, split: str, width: int, height: int, K, T_world_cam, scene_seed: int,
                scene_index: int, frame: int, camera: int, sensor: str, crop: dict | None = None,
                static_labels: bool = False) -> dict:
    """An images[] entry; `crop` ({instance_id, frame_box}) for a view of the crop mode;
    static_labels: its mask carries the static scene's ids (edgemap.masks)."""
    extra = {} if crop is None else {"crop": {"instance_id": int(crop["instance_id"]),
                                              "frame_box": [float(a) for a in crop["frame_box"]]}}
    entry = {
        "id": int(img_id), "file_name": f"{stem(img_id)}.jpg", "width": int(width), "height": int(height),
        "depth_file": f"depth/{split}/{stem(img_id)}.png", "mask_file": f"masks/{split}/{stem(img_id)}.png",
        "K": np.asarray(K, float).round(6).tolist(),
        "T_world_cam": [round(float(a), 7) for a in np.asarray(T_world_cam, float).ravel()],
        "scene_seed": int(scene_seed), "scene_index": int(scene_index), "frame": int(frame),
        "camera": int(camera), "sensor": sensor, **extra,
    }
    if static_labels:
        entry[masks.STATIC_LABELS_KEY] = True
    return entry


def coco_document(cls: str, images: list[dict], annotations: list[dict], info: dict | None = None) -> dict:
    info = dict(info or {})
    info.setdefault("format_version", FORMAT_VERSION)
    info.setdefault("keypoint_schema_version", SCHEMA_VERSION)
    return {"info": info, "licenses": [], "images": images, "annotations": annotations,
            "categories": [class_schema(cls).coco_category(), *masks.coco_mask_categories()]}


def write_annotations(path, cls: str, images: list[dict], annotations: list[dict], info: dict | None = None) -> Path:
    ids = [a["id"] for a in annotations]
    if len(ids) != len(set(ids)):
        raise DatasetError(f"{path}: duplicate annotation ids")
    if len({i["id"] for i in images}) != len(images):
        raise DatasetError(f"{path}: duplicate image ids")
    return atomic_write_text(path, json.dumps(coco_document(cls, images, annotations, info)))


def load_annotations(path) -> dict:
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: annotation file not found") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from None
    for key in ("images", "annotations", "categories"):
        if not isinstance(doc.get(key), list):
            raise DatasetError(f"{path}: field '{key}' missing or not a list")
    return doc


def annotations_path(root, split: str) -> Path:
    return Path(root) / "annotations" / f"{split}.json"


def pose_matrix(flat) -> np.ndarray:
    """16 row-major numbers -> (4, 4)."""
    return np.asarray(flat, float).reshape(4, 4)
