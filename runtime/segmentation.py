"""Detection and instance segmentation for the edge node.

The interface is one method: `Detector.detect(frame) -> list[Detection2D]`, one entry per
object instance with its class, COCO box, visible-pixel mask and score. Two detectors:
- GroundTruthDetector: a recording's own masks (instance masks of the project's recordings, or
  BEHAVE's obj_rend_mask with the sequence's known object class), minus the person mask.
- OnnxSegmenter: a user's ONNX semantic segmentation network (per-pixel classes from its JSON
  card, e.g. background/chair/table/person); instances are split by clustering the class's
  depth points in 3D.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from scipy.spatial import cKDTree

from runtime import pointcloud
from runtime.behave import CATEGORY_OF_OBJECT
from runtime.keypoints import ModelCardError, pick_providers
from runtime.schema import CLASSES, SEG_CLASSES
from runtime.sources import Frame


@dataclass
class Detection2D:
    cls: str
    box: np.ndarray  # (4,) COCO [x, y, w, h] pixels
    mask: np.ndarray  # (H, W) bool, the visible pixels of the instance
    score: float = 1.0
    object_name: str | None = None  # known from ground truth, else None
    keypoints_2d: np.ndarray | None = None  # (K, 3) ground-truth [u, v, visibility] if known


class Detector(Protocol):
    def detect(self, frame: Frame) -> list[Detection2D]:
        ...


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """COCO box [x, y, w, h] of a (H, W) bool mask, None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], float)


class GroundTruthDetector:
    """Detections from a recording's masks. classes: object name -> class, for recordings whose
    object names are not BEHAVE's (e.g. {model.name: model.cls for model in objects})."""

    def __init__(self, classes: dict[str, str] | None = None, min_pixels: int = 50):
        self.classes = dict(classes or {})
        self.min_pixels = min_pixels

    def _class(self, name: str | None, fallback: str | None = None) -> str | None:
        cls = self.classes.get(name) or fallback or CATEGORY_OF_OBJECT.get(name or "")
        return cls if cls in CLASSES else None

    def detect(self, frame: Frame) -> list[Detection2D]:
        person = frame.person_mask if frame.person_mask is not None else np.zeros(frame.depth_m.shape, bool)
        out = []
        if frame.instance_mask is not None and frame.gt_objects:
            for g in frame.gt_objects:
                full = frame.instance_mask == g.instance_id
                self._add(out, self._class(g.name, g.cls), full, full & ~person, g.name, g.keypoints_2d)
        elif frame.object_mask is not None:
            g = next((g for g in frame.gt_objects if g.name == frame.object_name), None)
            self._add(out, self._class(frame.object_name, g.cls if g else None), frame.object_mask,
                      frame.object_mask & ~person, frame.object_name, g.keypoints_2d if g else None)
        return out

    def _add(self, out, cls, full, visible, name, keypoints):
        # The box comes from the full silhouette (as ground-truth boxes do); the mask is the
        # visible part, which is what the depth shows.
        box = mask_box(full)
        if cls is None or box is None or visible.sum() < self.min_pixels:
            return
        out.append(Detection2D(cls, box, visible, 1.0, name, keypoints))


class OnnxSegmenter:
    """Semantic segmentation with ONNX Runtime; card beside the model (MODEL.json):
    classes (list, index = output channel, names from schema.SEG_CLASSES), input_width,
    input_height, color_order, mean, std (0-1 scale after /255), output: "logits" (N, C, h, w)
    at any resolution (resized to the image). Instances: 3D clusters of each class's pixels."""

    def __init__(self, onnx_path: str | Path, cluster_radius: float = 0.05, min_pixels: int = 200,
                 stride: int = 2):
        import onnxruntime as ort

        self.path = Path(onnx_path)
        card_path = self.path.with_suffix(".json")
        try:
            card = json.loads(card_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ModelCardError(card_path, "-", f"cannot read the card ({e})") from None
        classes = card.get("classes")
        if not isinstance(classes, list) or any(c not in SEG_CLASSES for c in classes):
            raise ModelCardError(card_path, "classes", f"must be a list of names from {SEG_CLASSES}")
        for key in ("input_width", "input_height"):
            if not isinstance(card.get(key), int):
                raise ModelCardError(card_path, key, "missing or not an integer")
        self.classes = classes
        self.size = (card["input_width"], card["input_height"])
        self.bgr = card.get("color_order", "RGB") == "BGR"
        self.mean = np.asarray(card.get("mean", [0.0, 0.0, 0.0]), np.float32)
        self.std = np.asarray(card.get("std", [1.0, 1.0, 1.0]), np.float32)
        self.session = ort.InferenceSession(str(self.path), providers=pick_providers(ort.get_available_providers()))
        self.input_name = self.session.get_inputs()[0].name
        self.cluster_radius, self.min_pixels, self.stride = cluster_radius, min_pixels, stride

    def labels(self, image_rgb: np.ndarray) -> np.ndarray:
        """(H, W) int class index per pixel."""
        h, w = image_rgb.shape[:2]
        img = cv2.resize(image_rgb[..., ::-1] if self.bgr else image_rgb, self.size, interpolation=cv2.INTER_LINEAR)
        x = ((img.astype(np.float32) / 255.0 - self.mean) / self.std).transpose(2, 0, 1)[None]
        logits = self.session.run(None, {self.input_name: np.ascontiguousarray(x)})[0][0]
        lab = logits.argmax(0).astype(np.uint8)
        return cv2.resize(lab, (w, h), interpolation=cv2.INTER_NEAREST)

    def detect(self, frame: Frame) -> list[Detection2D]:
        lab = self.labels(frame.color)
        out = []
        for ci, name in enumerate(self.classes):
            if name not in CLASSES:
                continue
            for mask in split_instances(lab == ci, frame, self.cluster_radius, self.min_pixels, self.stride):
                out.append(Detection2D(name, mask_box(mask), mask, 1.0))
        return out


def split_instances(mask: np.ndarray, frame: Frame, radius: float, min_pixels: int, stride: int = 2) -> list[np.ndarray]:
    """Split a class mask (H, W) into instance masks by Euclidean clustering of its depth points.

    Clustering runs on every `stride`-th pixel; the remaining pixels join their nearest
    clustered point's instance."""
    valid = mask & (frame.depth_m > 0)
    sub = np.zeros_like(valid)
    sub[::stride, ::stride] = valid[::stride, ::stride]
    v, u = np.nonzero(sub)
    if len(v) == 0:
        return []
    pts = pointcloud.depth_points(frame.depth_m, sub, frame.K, frame.pointcloud_table)
    clusters = pointcloud.euclidean_clusters(pts, radius, max(1, min_pixels // (stride * stride)))
    if not clusters:
        return []
    labels = np.full(len(pts), -1)
    for i, c in enumerate(clusters):
        labels[c] = i
    keep = labels >= 0
    all_pts = pointcloud.depth_points(frame.depth_m, valid, frame.K, frame.pointcloud_table)
    d, nn = cKDTree(pts[keep]).query(all_pts, distance_upper_bound=radius)
    vv, uu = np.nonzero(valid)
    out = []
    for i in range(len(clusters)):
        m = np.zeros_like(mask)
        sel = np.isfinite(d)
        sel[sel] = labels[keep][nn[sel]] == i
        m[vv[sel], uu[sel]] = True
        if m.sum() >= min_pixels:
            out.append(m)
    return out
