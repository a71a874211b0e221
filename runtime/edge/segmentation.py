"""Detection and instance segmentation for the edge node.

The interface is one method: `Detector.detect(frame) -> list[Detection2D]`, one entry per
object instance with its class, COCO box, visible-pixel mask and score. Two detectors:
- GroundTruthDetector: a recording's own masks (instance masks of the project's recordings, or
  BEHAVE's obj_rend_mask with the sequence's known object class), minus the person mask; the
  static scene's classes from the instance mask's static ids where it has them.
- OnnxSegmenter: an ONNX semantic segmentation network (the zoo's, or a user's; per-pixel
  classes from its JSON card, e.g. background/chair/table/person, and floor/wall/ceiling where
  it was trained with static labels, which the static view then takes); instances are split by
  clustering the class's depth points in 3D.
- OnnxDetector: a user's own ONNX box detector (boxes, scores, labels; card in docs/edge.md);
  each box's instance pixels are the largest depth cluster inside it (or the segmenter's class
  pixels inside it, when a segmenter is given too).
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
from scipy.spatial import cKDTree

from runtime.edge import pointcloud
from edgemap import masks
from edgemap.behave import CATEGORY_OF_OBJECT
from edgemap.config import ConfigError
from edgemap.model_card import ModelCardError, card_path, load_segmentation_card
from runtime.edge.keypoints import pick_providers
from edgemap.schema import CLASSES, SEG_CLASSES, STATIC_SEG_CLASSES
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
    """detect: the frame's object instances. A detector may also have person_mask(frame) ->
    (H, W) bool or None: the pixels it knows to be people, which the edge leaves out of
    segments and of the floor fit (detector_person_mask)."""

    def detect(self, frame: Frame) -> list[Detection2D]:
        ...


def detector_person_mask(detector, frame: Frame) -> np.ndarray | None:
    """The person pixels `detector` gives for `frame` (after its detect), None if it has none:
    a recording's person mask only reaches the edge through the ground-truth detector, never
    in online mode."""
    fn = getattr(detector, "person_mask", None)
    return fn(frame) if callable(fn) else None


def mask_box(mask: np.ndarray) -> np.ndarray | None:
    """COCO box [x, y, w, h] of a (H, W) bool mask, None if empty."""
    cols = np.flatnonzero(mask.any(0))  # any() along an axis: far cheaper than nonzero on the mask
    if len(cols) == 0:
        return None
    rows = np.flatnonzero(mask.any(1))
    return np.array([cols[0], rows[0], cols[-1] - cols[0] + 1, rows[-1] - rows[0] + 1], float)


class GroundTruthDetector:
    """Detections from a recording's masks. classes: object name -> class, for recordings whose
    object names are not BEHAVE's (e.g. {model.name: model.cls for model in objects}).
    keypoints: attach the recording's 2D keypoints too (False: masks only, so classes without
    a keypoint model get segment-only poses, not ground-truth keypoints)."""

    def __init__(self, classes: dict[str, str] | None = None, min_pixels: int = 50, keypoints: bool = True):
        self.classes = dict(classes or {})
        self.min_pixels = min_pixels
        self.keypoints = keypoints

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

    def person_mask(self, frame: Frame) -> np.ndarray | None:
        """The recording's person mask (ground truth, like the object masks)."""
        return frame.person_mask

    def frame_classes(self, frame: Frame) -> tuple[list[str], np.ndarray] | None:
        """(SEG_CLASSES, (H, W) class index) of the static scene from the recording's instance
        mask where it has the static ids (edgemap.masks), for the static view; None otherwise
        (older recordings: the view is labelled by geometry)."""
        inst = frame.instance_mask
        if inst is None or not masks.is_static(inst).any():
            return None
        labels = np.zeros(inst.shape, np.uint8)  # background: furniture, objects, the rest
        for r, seg_class in masks.STATIC_CLASSES.values():
            labels[masks.in_range(inst, r)] = SEG_CLASSES.index(seg_class)
        return list(SEG_CLASSES), labels

    def _add(self, out, cls, full, visible, name, keypoints):
        # The box comes from the full silhouette (as ground-truth boxes do); the mask is the
        # visible part, which is what the depth shows.
        box = mask_box(full)
        if cls is None or box is None or visible.sum() < self.min_pixels:
            return
        out.append(Detection2D(cls, box, visible, 1.0, name, keypoints if self.keypoints else None))


def _read_card(onnx_path: Path) -> dict:
    return load_segmentation_card(card_path(onnx_path))


def _session(path: Path, threads: int = 0):
    """An onnxruntime session on the best provider present; threads 0: onnxruntime's default."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads > 0:
        opts.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), opts, providers=pick_providers(ort.get_available_providers()))


def _preprocess(image_rgb: np.ndarray, card: dict) -> np.ndarray:
    """Whole image resized to the card's input, scaled to 0-1, normalised: (1, 3, h, w) float32."""
    img = image_rgb[..., ::-1] if card.get("color_order", "RGB") == "BGR" else image_rgb
    img = cv2.resize(img, (card["input_width"], card["input_height"]), interpolation=cv2.INTER_AREA)
    mean = np.asarray(card.get("mean", [0.0, 0.0, 0.0]), np.float32)[:, None, None]
    std = np.asarray(card.get("std", [1.0, 1.0, 1.0]), np.float32)[:, None, None]
    # Channels first into the float32 batch, then the same float32 operations per element, in
    # place (no temporaries of the whole image).
    batch = np.empty((1, 3) + img.shape[:2], np.float32)
    chw = batch[0]
    chw[...] = img.transpose(2, 0, 1)
    chw /= np.float32(255.0)
    chw -= mean
    chw /= std
    return batch


def _argmax0(prob: np.ndarray) -> np.ndarray:
    """(H, W) uint8 prob.argmax(0) of a (C, H, W) array, C < 256 (the first channel wins ties,
    as in argmax): in-place passes over whole images, faster than argmax across the strided axis."""
    lab = np.zeros(prob.shape[1:], np.uint8)
    best = prob[0].copy()
    better = np.empty(prob.shape[1:], bool)
    for c in range(1, len(prob)):
        np.greater(prob[c], best, out=better)
        np.copyto(lab, c, where=better)
        np.maximum(best, prob[c], out=best)
    return lab


def _softmax(logits: np.ndarray, axis: int = 0) -> np.ndarray:
    """float32 softmax along `axis`; exp and the division in place on one array."""
    e = np.subtract(logits, logits.max(axis=axis, keepdims=True), dtype=np.float32)
    np.exp(e, out=e)
    e /= e.sum(axis=axis, keepdims=True)
    return e


REFERENCE_PIXELS = 640 * 480  # image area that OnnxSegmenter's min_pixels is given for


class OnnxSegmenter:
    """Semantic segmentation with ONNX Runtime; card beside the model (MODEL.json):
    classes (list, index = output channel, names from schema.SEG_CLASSES), input_width,
    input_height, color_order, mean, std (0-1 scale after /255), output: "logits" (N, C, h, w)
    at any resolution (resized to the image). Instances: 3D clusters of each class's pixels.
    `min_pixels`: the smallest instance at 640x480, scaled with the image's area (as the
    generator's labels scale theirs). `class_weights` ({class: weight}, the rest 1) multiply the
    network's class probabilities before the per-pixel decision: a prior shift towards the
    object classes, which the network, trained on frames that are mostly background, calls too
    rarely where they are small (docs/edge.md). The other arguments as configs/runtime.yaml
    `segmenter:`."""

    def __init__(self, onnx_path: str | Path, cluster_radius: float = 0.05, min_pixels: int = 150,
                 stride: int = 3, threads: int = 0, grow: bool = True, class_weights: dict | None = None,
                 grow_shared: bool = False, cluster_noise_sigmas: float = 0.0, stereo_baseline_m: float = 0.095,
                 stereo_disparity_sigma_px: float = 0.08):
        self.path = Path(onnx_path)
        card = self.card = _read_card(self.path)
        classes = card.get("classes")
        if not isinstance(classes, list) or any(c not in SEG_CLASSES for c in classes):
            raise ModelCardError(self.path.with_suffix(".json"), "classes", f"must be a list of names from {SEG_CLASSES}")
        self.classes = classes
        self.size = (card["input_width"], card["input_height"])
        self.session = _session(self.path, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.cluster_radius, self.min_pixels, self.stride = cluster_radius, min_pixels, stride
        self.grow, self.grow_shared = grow, grow_shared
        # The instance clustering's reach along the ray (pointcloud.range_compressed), as the edge's.
        self.noise = (float(cluster_noise_sigmas), float(stereo_baseline_m), float(stereo_disparity_sigma_px))
        self.log_prior = self._log_prior(class_weights or {})
        self._last = None  # (the colour image, its labels) of the last detect

    def _log_prior(self, weights: dict) -> np.ndarray | None:
        """log(weight) per output channel, added to the logits (softmax(l + log w) is p * w
        renormalised); None where every weight is 1."""
        if not isinstance(weights, dict):
            raise ConfigError(f"runtime config: field 'segmenter.class_weights': must be a mapping "
                              f"{{class: weight}}, got {weights!r}")
        for name, w in weights.items():
            if name not in self.classes:
                raise ConfigError(f"runtime config: field 'segmenter.class_weights.{name}': not a class of "
                                  f"{self.path.name} ({', '.join(self.classes)})")
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not w > 0:
                raise ConfigError(f"runtime config: field 'segmenter.class_weights.{name}': must be a "
                                  f"positive number, got {w!r}")
        prior = np.log(np.array([float(weights.get(c, 1.0)) for c in self.classes], np.float32))
        return prior[:, None, None] if prior.any() else None

    @classmethod
    def from_config(cls, onnx_path: str | Path, cfg: dict | None = None, threads: int = 0) -> "OnnxSegmenter":
        """From configs/runtime.yaml's `segmenter:` section (missing keys: the defaults)."""
        cfg = dict(cfg or {})
        known = [k for k in inspect.signature(cls.__init__).parameters if k not in ("self", "onnx_path", "threads")]
        unknown = set(cfg) - set(known)
        if unknown:
            raise ConfigError(f"runtime config: field 'segmenter.{sorted(unknown)[0]}': unknown key "
                              f"({', '.join(known)})")
        return cls(onnx_path, threads=threads, **cfg)

    def instance_min_pixels(self, shape: tuple[int, int]) -> int:
        """min_pixels for an image of this (H, W): the 640x480 figure scaled with the area."""
        return max(1, int(round(self.min_pixels * shape[0] * shape[1] / REFERENCE_PIXELS)))

    def probabilities(self, image_rgb: np.ndarray) -> np.ndarray:
        """(C, H, W) float32 class probabilities at the image's size (softmax of the logits,
        resized bilinearly, as in training.segmentation)."""
        h, w = image_rgb.shape[:2]
        logits = self.session.run(None, {self.input_name: _preprocess(image_rgb, self.card)})[0][0]
        if self.log_prior is not None:
            logits = logits + self.log_prior
        prob = _softmax(logits)
        out = np.empty((len(prob), h, w), np.float32)
        for p, o in zip(prob, out):  # each channel resized straight into the output (no stack copy)
            cv2.resize(p, (w, h), dst=o, interpolation=cv2.INTER_LINEAR)
        return out

    def labels(self, image_rgb: np.ndarray) -> np.ndarray:
        """(H, W) uint8 class index per pixel."""
        return _argmax0(self.probabilities(image_rgb))

    def person_mask(self, frame: Frame) -> np.ndarray | None:
        """The pixels the network labels person (None if it has no person class); reuses the
        labels of the last detect when it was this frame's."""
        if "person" not in self.classes:
            return None
        same = self._last is not None and self._last[0] is frame.color
        return (self._last[1] if same else self.frame_labels(frame)) == self.classes.index("person")

    def frame_classes(self, frame: Frame) -> tuple[list[str], np.ndarray]:
        """(classes, (H, W) class index per pixel) of `frame`: the last detect's labels when they
        were this frame's (the static view asks right after detecting)."""
        same = self._last is not None and self._last[0] is frame.color
        return self.classes, (self._last[1] if same else self.frame_labels(frame))

    def frame_labels(self, frame: Frame) -> np.ndarray:
        """labels(frame.color), run now and kept for person_mask of the same frame (the edge asks
        right after detecting, so the two share one network run)."""
        self._last = (frame.color, self.labels(frame.color))
        return self._last[1]

    def detect(self, frame: Frame) -> list[Detection2D]:
        prob = self.probabilities(frame.color)
        lab = _argmax0(prob)
        self._last = (frame.color, lab)  # for person_mask of the same frame
        out = []
        free = np.zeros(lab.shape, bool)
        for i in (i for i, c in enumerate(self.classes) if c == "background" or c in STATIC_SEG_CLASSES):
            free |= lab == i  # np.isin sorts the whole image; an equality per class is linear
        for ci, name in enumerate(self.classes):
            if name not in CLASSES:
                continue
            for mask in split_instances(lab == ci, frame, self.cluster_radius, self.instance_min_pixels(lab.shape),
                                        self.stride, self.noise):
                # Score: the mean class probability over the instance (ranks detections for box AP).
                box = mask_box(mask)
                out.append(Detection2D(name, box, mask, _mean_in_box(prob[ci], mask, box)))
        if self.grow and frame.floor_world is not None:
            pixels = {c: lab == i for i, c in enumerate(self.classes) if c in CLASSES}
            out = grow_detections(out, free, frame, self.cluster_radius, self.stride, class_pixels=pixels,
                                  shared=self.grow_shared)
        return out


def _mean_in_box(values: np.ndarray, mask: np.ndarray, box: np.ndarray) -> float:
    """values[mask].mean() of a mask with COCO box `box`: the same elements in the same order,
    selected inside the box instead of over the whole image."""
    x, y, w, h = (int(b) for b in box)
    return float(values[y:y + h, x:x + w][mask[y:y + h, x:x + w]].mean())


class OnnxDetector:
    """A user's own ONNX box detector. Card `model.json` beside `model.onnx`:

    - `classes`: list, index = label id; names outside schema.CLASSES (e.g. "person") are ignored
    - `input_width`, `input_height`; optional `color_order` (RGB), `mean`, `std` (as OnnxSegmenter)
    - `outputs`: names of the three output tensors, default {"boxes": "boxes", "scores": "scores",
      "labels": "labels"}; boxes (N, 4) [x1, y1, x2, y2] in input pixels (a leading batch axis of
      1 is dropped), scores (N,), labels (N,) integers
    - optional `score_threshold` (default 0.5)

    Boxes are scaled to the image. The instance's pixels (the point cloud the edge uses) are the
    segmenter's class pixels inside the box when a segmenter is given, else the largest Euclidean
    cluster of the box's depth points (floor points removed when the frame has a floor plane).
    """

    def __init__(self, onnx_path: str | Path, segmenter: OnnxSegmenter | None = None, cluster_radius: float = 0.05,
                 min_pixels: int = 200, stride: int = 2, floor_margin: float = 0.02, threads: int = 0):
        self.path = Path(onnx_path)
        card_path = self.path.with_suffix(".json")
        card = self.card = _read_card(self.path)
        classes = card.get("classes")
        if not isinstance(classes, list) or not all(isinstance(c, str) for c in classes):
            raise ModelCardError(card_path, "classes", "must be a list of class names (index = label id)")
        self.classes = classes
        self.session = _session(self.path, threads)
        names = {o.name for o in self.session.get_outputs()}
        self.outputs = {"boxes": "boxes", "scores": "scores", "labels": "labels", **(card.get("outputs") or {})}
        for key, name in self.outputs.items():
            if name not in names:
                raise ModelCardError(card_path, f"outputs.{key}", f"the model has no output {name!r} (it has {sorted(names)})")
        self.input_name = self.session.get_inputs()[0].name
        self.threshold = float(card.get("score_threshold", 0.5))
        self.segmenter = segmenter
        self.cluster_radius, self.min_pixels, self.stride, self.floor_margin = cluster_radius, min_pixels, stride, floor_margin

    def boxes(self, image_rgb: np.ndarray) -> list[tuple[str, np.ndarray, float]]:
        """[(class, [x1, y1, x2, y2] image pixels, score)] above the threshold, object classes only."""
        h, w = image_rgb.shape[:2]
        keys = ["boxes", "scores", "labels"]
        res = self.session.run([self.outputs[k] for k in keys], {self.input_name: _preprocess(image_rgb, self.card)})
        boxes, scores, labels = (np.asarray(r) for r in res)
        boxes = boxes.reshape(-1, 4).astype(np.float64)
        scores, labels = scores.reshape(-1), labels.reshape(-1).astype(int)
        scale = np.array([w / self.card["input_width"], h / self.card["input_height"]] * 2)
        out = []
        for b, s, lab in zip(boxes * scale, scores, labels):
            name = self.classes[lab] if 0 <= lab < len(self.classes) else None
            if name in CLASSES and s >= self.threshold:
                out.append((name, np.clip(b, 0, [w, h, w, h]), float(s)))
        return out

    def person_mask(self, frame: Frame) -> np.ndarray | None:
        """The segmenter's person pixels when one is given; a box detector alone knows none."""
        return self.segmenter.person_mask(frame) if self.segmenter is not None else None

    def detect(self, frame: Frame) -> list[Detection2D]:
        h, w = frame.depth_m.shape
        lab = None
        if self.segmenter is not None:
            lab = self.segmenter.frame_labels(frame)
        out = []
        for name, (x1, y1, x2, y2), score in self.boxes(frame.color):
            inside = np.zeros((h, w), bool)
            inside[int(y1):int(np.ceil(y2)), int(x1):int(np.ceil(x2))] = True
            if lab is not None:
                inside &= lab == self.segmenter.classes.index(name) if name in self.segmenter.classes else False
            else:
                inside &= ~self._floor(frame)
            parts = split_instances(inside, frame, self.cluster_radius, self.min_pixels, self.stride)
            if parts:
                box = np.array([x1, y1, x2 - x1, y2 - y1], float)  # the detector's box is the crop box
                out.append(Detection2D(name, box, _central_part(parts, box), score))
        return out

    def _floor(self, frame: Frame) -> np.ndarray:
        """(H, W) bool: pixels within floor_margin of the frame's floor plane (none if unknown)."""
        if frame.floor_world is None:
            return np.zeros(frame.depth_m.shape, bool)
        valid = frame.depth_m > 0
        pts = pointcloud.depth_points(frame.depth_m, valid, frame.K, frame.pointcloud_table)
        T = frame.T_world_cam
        world = pts @ T[:3, :3].T + T[:3, 3]
        n, d = np.asarray(frame.floor_world[:3]), float(frame.floor_world[3])
        near = np.abs(world @ n + d) < self.floor_margin
        out = np.zeros(frame.depth_m.shape, bool)
        vv, uu = np.nonzero(valid & np.isfinite(frame.depth_m))
        out[vv[near], uu[near]] = True
        return out


def _central_part(parts: list[np.ndarray], box: np.ndarray) -> np.ndarray:
    """The cluster with the most pixels in the central half of the box: a detector centres its
    box on the object, while background and neighbours reach in from the box's sides."""
    x, y, w, h = box
    inner = np.zeros_like(parts[0])
    inner[int(y + h / 4):int(np.ceil(y + 3 * h / 4)), int(x + w / 4):int(np.ceil(x + 3 * w / 4))] = True
    return max(parts, key=lambda m: int((m & inner).sum()))


def grow_instance(mask: np.ndarray, free: np.ndarray, frame: Frame, radius: float = 0.05, stride: int = 2,
                  floor_margin: float = 0.03, reach: tuple[float, float, float] = (0.3, 1.0, 1.0),
                  min_overlap: float = 0.3, footprint_margin: float = 0.05) -> np.ndarray:
    """An instance mask grown over the depth points that belong to the same object.

    A small segmentation network at a coarse stride misses thin parts (chair and table legs,
    backrest bars) and so gives boxes and point clouds without them. Depth sees those parts.
    Candidates: the pixels in the box, enlarged by `reach` (fractions of its longer side: to
    each side, above, below), that the network called background, with depth, and more
    than floor_margin above the floor. They are split into Euclidean clusters (split_instances)
    together with the instance; a cluster joins it when it is connected to it in 3D (overlaps
    at least min_overlap of it), or when it stands under or over it: most of its points inside
    the instance's footprint on the floor (convex hull, grown by footprint_margin), as legs do
    whose joint with the top is hidden. Needs the frame's floor plane (the floor would connect
    everything); without one the mask is returned as it is. Written here: no library grows a
    depth segment from a 2D seed."""
    if frame.floor_world is None or not mask.any():
        return mask
    y0, y1, x0, x1 = _grow_region(mask, reach)
    # Work inside the region only, which keeps the cost to the object's size rather than the
    # image's.
    vv, uu, pts, in_mask, xy = _candidates(frame, free, mask, (y0, y1, x0, x1), floor_margin)
    # The parts are split_instances' clusters of the candidates (min_pixels 1: every cluster).
    labels, count = _instance_labels(vv, uu, pts, float(frame.K[0, 0]), radius, 1, stride)
    sel = _joining(labels, count, in_mask, xy, int(mask[y0:y1, x0:x1].sum()), min_overlap, footprint_margin)
    out = mask.copy()
    out[vv[sel] + y0, uu[sel] + x0] = True
    return out


def grow_shared(masks: list[np.ndarray], free: np.ndarray, frame: Frame, radius: float = 0.05, stride: int = 2,
                floor_margin: float = 0.03, reach: tuple[float, float, float] = (0.3, 1.0, 1.0),
                min_overlap: float = 0.3, footprint_margin: float = 0.05) -> list[np.ndarray]:
    """grow_instance for several seeds of one class with one clustering: the candidates of
    every seed's region (the same `free` pixels) are clustered together, over the union of the
    regions, and each seed's joining test runs on its own region's part of those clusters.

    The seeds of one object and of neighbouring objects have regions that overlap (on the
    bench frame the 20 seeds' regions cover 1.2 times the image), so clustering each region
    on its own repeats most of the work. The result differs from grow_instance's where two
    parts of a region connect only through points outside it (they are one cluster here), on
    the stride grid (anchored at the union's corner, not the region's) and in the far-range
    radius (from the union's depths); docs/edge.md gives what that changes."""
    if frame.floor_world is None or not masks:
        return list(masks)
    regions = [_grow_region(m, reach) if m.any() else None for m in masks]
    used = [r for r in regions if r is not None]
    if not used:
        return list(masks)
    box = (min(r[0] for r in used), max(r[1] for r in used), min(r[2] for r in used), max(r[3] for r in used))
    y0, y1, x0, x1 = box
    inside = np.zeros(free.shape, bool)  # the union of the regions
    seeds = np.zeros(free.shape, bool)
    for m, r in zip(masks, regions):
        if r is not None:
            inside[r[0]:r[1], r[2]:r[3]] = True
            seeds |= m
    vv, uu, pts, in_seeds, xy = _candidates(frame, free & inside, seeds, box, floor_margin)
    labels, count = _instance_labels(vv, uu, pts, float(frame.K[0, 0]), radius, 1, stride)
    plane = pointcloud.transform_plane(frame.T_cam_world, np.asarray(frame.floor_world, float))
    # Candidates near the floor are there for the seed they belong to only (as in grow_instance).
    low = in_seeds & ~(pointcloud.plane_distance(plane, pts) > floor_margin)
    v, u = vv + y0, uu + x0
    out = []
    for m, r in zip(masks, regions):
        if r is None:
            out.append(m)
            continue
        ry0, ry1, rx0, rx1 = r
        # The candidates come in row-major order (np.nonzero's): the region's rows are one slice.
        a, b = np.searchsorted(v, [ry0, ry1])
        part = a + np.flatnonzero((u[a:b] >= rx0) & (u[a:b] < rx1))
        own = m[v[part], u[part]]
        keep = own | ~low[part]
        part, own = part[keep], own[keep]
        sel = _joining(labels[part], count, own, xy[part], int(m[ry0:ry1, rx0:rx1].sum()), min_overlap,
                       footprint_margin)
        grown = m.copy()
        grown[v[part[sel]], u[part[sel]]] = True
        out.append(grown)
    return out


def _grow_region(mask: np.ndarray, reach: tuple[float, float, float]) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the mask's box enlarged by reach (fractions of its longer side: to each
    side, above, below), clipped to the image."""
    h, w = mask.shape
    x, y, bw, bh = mask_box(mask)
    side = max(bw, bh)  # a seed may be a thin strip (a seat seen edge-on): reach by the longer side
    x0, x1 = int(max(0, x - reach[0] * side)), int(min(w, np.ceil(x + bw + reach[0] * side)))
    y0, y1 = int(max(0, y - reach[1] * side)), int(min(h, np.ceil(y + bh + reach[2] * side)))
    return y0, y1, x0, x1


def _candidates(frame: Frame, free: np.ndarray, seed: np.ndarray, region: tuple[int, int, int, int],
                floor_margin: float):
    """The growing candidates of a region (y0, y1, x0, x1): the seed's pixels with depth and the
    `free` pixels more than floor_margin above the floor, as (v, u) in the region, camera
    points (back-projected once; a crop of the frame with K shifted to it: the same rays),
    whether in the seed, and floor coordinates (N, 2)."""
    y0, y1, x0, x1 = region
    K = np.array(frame.K, float)
    K[0, 2] -= x0
    K[1, 2] -= y0
    table = frame.pointcloud_table[y0:y1, x0:x1] if frame.pointcloud_table is not None else None
    depth, mask = frame.depth_m[y0:y1, x0:x1], seed[y0:y1, x0:x1]
    sel = (free[y0:y1, x0:x1] | mask) & (depth > 0) & np.isfinite(depth)
    vv, uu = np.nonzero(sel)
    # Depth and seed flags by the same boolean selection (nonzero's order), not gathered by index.
    pts = pointcloud.ray_points(vv, uu, depth[sel], K, None if table is None else table[vv, uu])
    plane = pointcloud.transform_plane(frame.T_cam_world, np.asarray(frame.floor_world, float))
    in_mask = mask[sel]
    keep = in_mask | (pointcloud.plane_distance(plane, pts) > floor_margin)
    vv, uu, pts, in_mask = vv[keep], uu[keep], pts[keep], in_mask[keep]
    # Floor coordinates (2D) of points: drop the component along the plane normal.
    n = plane[:3] / np.linalg.norm(plane[:3])
    e1 = _cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = _cross(n, e1)
    return vv, uu, pts, in_mask, np.stack([pts @ e1, pts @ e2], 1)


def _cross(a, b) -> np.ndarray:
    """np.cross of two 3-vectors (the same products and differences), without its general
    broadcasting machinery (tens of microseconds a call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]], float)


def _joining(labels: np.ndarray, count: int, in_mask: np.ndarray, xy: np.ndarray, mask_pixels: int,
             min_overlap: float, footprint_margin: float) -> np.ndarray:
    """(N,) bool: candidates whose part joins the instance (in_mask: its own pixels): the part
    overlaps at least min_overlap of the instance's mask_pixels, or most of its points outside
    the instance stand inside the instance's footprint on the floor."""
    overlap = np.bincount(labels[in_mask] + 1, minlength=count + 1)[1:]
    joins = overlap >= min_overlap * mask_pixels
    # The footprint test only for the points outside the instance whose part does not join
    # already (and has one): the others' results would not change `joins`.
    outer = np.flatnonzero(~in_mask)
    outer = outer[labels[outer] >= 0]
    outer = outer[~joins[labels[outer]]]
    inside = _footprint_test(xy[in_mask], footprint_margin) if len(outer) else None
    if inside is not None:
        part = labels[outer]
        total = np.bincount(part, minlength=count)
        within = np.bincount(part, inside(xy[outer]), minlength=count)
        joins |= (total > 0) & (within / np.maximum(total, 1) > 0.6)
    sel = labels >= 0
    sel[sel] = joins[labels[sel]]
    return sel


def _footprint_test(own: np.ndarray, margin: float):
    """The instance's footprint on the floor: a function (M, 2) floor points -> (M,) bool, inside
    the convex hull of its own floor points (N, 2) moved `margin` away from their centroid;
    None for fewer than 10 points or points on a line. Half-plane test of scipy's ConvexHull:
    the same region as a Delaunay triangulation's find_simplex >= 0, without triangulating
    thousands of points."""
    from scipy.spatial import ConvexHull, QhullError

    if len(own) < 10:
        return None
    # Column by column (the same arithmetic as on the (N, 2) array, where numpy would loop
    # over two-element rows): own + margin * d / max(|d|, 1e-9), d = own - centroid.
    centre = own.mean(0)
    dx, dy = own[:, 0] - centre[0], own[:, 1] - centre[1]
    length = np.maximum(np.sqrt(dx ** 2 + dy ** 2), 1e-9)
    gx, gy = own[:, 0] + margin * dx / length, own[:, 1] + margin * dy / length
    try:
        eq = ConvexHull(np.column_stack([gx, gy])).equations  # rows (nx, ny, c): n . p + c <= 0 inside
    except QhullError:  # all points on a line
        return None
    lo, hi = (gx.min(), gy.min()), (gx.max(), gy.max())

    def inside(xy: np.ndarray) -> np.ndarray:
        # The hull's box first (most points are far), one coordinate column at a time.
        x, y = xy[:, 0], xy[:, 1]
        out = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
        out[out] = np.all(xy[out] @ eq[:, :2].T + eq[:, 2] <= 1e-12, axis=1)
        return out

    return inside


def _box_inside(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of COCO box a's area inside COCO box b."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    return ix * iy / max(a[2] * a[3], 1e-9)


def grow_detections(dets: list[Detection2D], free: np.ndarray, frame: Frame, radius: float = 0.05,
                    stride: int = 2, floor_margin: float = 0.03, merge_overlap: float = 0.5,
                    class_pixels: dict[str, np.ndarray] | None = None, shared: bool = False) -> list[Detection2D]:
    """grow_instance for every detection (over `free` pixels and those of its own class in
    class_pixels, so the fragments of one object reach each other), then clean-up: a detection whose pixels lie mostly on
    the floor (the network's blob bled onto it) is dropped, and fragments of one object (which
    grow into the same object) are merged into the largest: a grown mask whose pixels lie for
    more than merge_overlap inside an earlier (larger) one of its class, or whose box lies for
    more than 80 % inside that one's box, joins it.

    shared: the candidates of all a class's seeds are clustered once, over the union of their
    regions (grow_shared), instead of once per seed over its own region."""
    plane = pointcloud.transform_plane(frame.T_cam_world, np.asarray(frame.floor_world, float))
    seeds = []
    for d in dets:
        pts = pointcloud.depth_points(frame.depth_m, d.mask, frame.K, frame.pointcloud_table)
        if len(pts) and np.mean(pointcloud.plane_distance(plane, pts) < floor_margin) > 0.8:
            continue
        seeds.append(d)
    # The pixels an instance may take (free plus its class's): one whole-image OR per class.
    own = {c: free | class_pixels[c] if class_pixels and c in class_pixels else free for c in {d.cls for d in seeds}}
    if shared:
        masks = {}
        for cls in own:
            group = [d for d in seeds if d.cls == cls]
            masks.update(zip(map(id, group), grow_shared([d.mask for d in group], own[cls], frame, radius, stride,
                                                         floor_margin)))
    else:
        masks = {id(d): grow_instance(d.mask, own[d.cls], frame, radius, stride, floor_margin) for d in seeds}
    grown = [Detection2D(d.cls, d.box, masks[id(d)], d.score, d.object_name, d.keypoints_2d) for d in seeds]
    sizes = {id(d): np.count_nonzero(d.mask) for d in grown}  # counted once: the sort and the merge test
    grown.sort(key=lambda d: -sizes[id(d)])
    boxes = {id(d): mask_box(d.mask) for d in grown}  # kept up to date as masks merge
    kept: list[Detection2D] = []
    for d in grown:
        n, box = sizes[id(d)], boxes[id(d)]
        host = next((k for k in kept if k.cls == d.cls and (_overlap(k.mask, boxes[id(k)], d.mask, box) > merge_overlap * n
                                                            or _box_inside(box, boxes[id(k)]) > 0.8)), None)
        if host is None:
            kept.append(d)
        else:
            host.mask = host.mask | d.mask
            host.score = max(host.score, d.score)
            boxes[id(host)] = mask_box(host.mask)
    for d in kept:
        d.box = boxes[id(d)]
    return kept


def _overlap(a: np.ndarray, box_a: np.ndarray, b: np.ndarray, box_b: np.ndarray) -> int:
    """Pixels in both masks (COCO boxes given), counted in the boxes' intersection only."""
    x0, y0 = int(max(box_a[0], box_b[0])), int(max(box_a[1], box_b[1]))
    x1 = int(min(box_a[0] + box_a[2], box_b[0] + box_b[2]))
    y1 = int(min(box_a[1] + box_a[3], box_b[1] + box_b[3]))
    if x1 <= x0 or y1 <= y0:
        return 0
    return np.count_nonzero(a[y0:y1, x0:x1] & b[y0:y1, x0:x1])


def split_instances(mask: np.ndarray, frame: Frame, radius: float, min_pixels: int, stride: int = 2,
                    noise: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[np.ndarray]:
    """Split a class mask (H, W) into instance masks by Euclidean clustering of its depth points.

    Clustering runs on every `stride`-th pixel; the remaining pixels join their nearest
    clustered point's instance. noise (sigmas, stereo baseline m, disparity sigma px): the
    clustering reaches `sigmas` stereo-noise sigmas along the ray where that exceeds the radius
    (pointcloud.range_compressed; sigmas 0: off)."""
    v, u, pts = pointcloud.masked_points(mask, frame.depth_m, frame.K, frame.pointcloud_table)
    sigmas, baseline, disparity = noise
    a = pointcloud.stereo_sigma_coefficient(float(frame.K[0, 0]), baseline, disparity)
    pts = pointcloud.range_compressed(pts, radius, a, sigmas)
    labels, count = _instance_labels(v, u, pts, float(frame.K[0, 0]), radius,
                                     max(1, min_pixels // (stride * stride)), stride)
    sizes = np.bincount(labels + 1, minlength=count + 1)[1:]
    out = []
    for i in np.flatnonzero(sizes >= min_pixels):  # only the instances kept get a full-size mask
        m = np.zeros_like(mask)
        sel = labels == i
        m[v[sel], u[sel]] = True
        out.append(m)
    return out


def _instance_labels(v: np.ndarray, u: np.ndarray, pts: np.ndarray, fx: float, radius: float, min_points: int,
                     stride: int) -> tuple[np.ndarray, int]:
    """(N,) instance label per pixel (v, u) with points pts (N, 3), -1 for none, and the count:
    split_instances' clustering. The pixels on the stride grid are clustered (largest cluster
    first, clusters under min_points dropped); the others take the label of the nearest grid
    point within the radius. A grid point is its own nearest (distance 0), and one of a dropped
    cluster has no kept point within the radius (it would be connected to it): only the
    off-grid pixels need the tree query."""
    labels = np.full(len(pts), -1)
    on_grid = (v % stride == 0) & (u % stride == 0)
    grid = pts[on_grid]
    if len(grid) == 0:
        return labels, 0
    # Far away, neighbouring sampled pixels are farther apart than `radius` (stride * z / f):
    # grow the radius to 1.5 sample spacings at the far end of the points, or one object would
    # fall apart into rows of pixels.
    radius = _grid_radius(grid[:, 2], fx, radius, stride)
    tree = pointcloud.kdtree(grid)
    count, grid_labels = pointcloud.cluster_ranks(grid, radius, min_points, tree)
    if count == 0:
        return labels, 0
    labels[on_grid] = grid_labels
    kept = grid_labels >= 0
    off = np.flatnonzero(~on_grid)
    # Most off-grid pixels settle without a search (_adjacent_labels); the rest query a tree.
    off = off[~_adjacent_labels(v, u, pts, on_grid, labels, off, stride, radius)]
    if len(off):
        labels[off] = _nearest_labels(grid[kept], grid_labels[kept], pts[off], radius,
                                      tree if kept.all() else None)
    return labels, count


def _nearest_labels(grid: np.ndarray, grid_labels: np.ndarray, query: np.ndarray, radius: float,
                    tree: cKDTree | None = None) -> np.ndarray:
    """(M,) label of the nearest grid point (N, 3) within the radius of each query point, -1 for
    none; tree: a pointcloud.kdtree of the grid if one was built.

    The labels are those of the default (balanced) tree's nearest point: on a pixel grid a
    pixel can be exactly as far from two grid points, and that tree's layout decided the tie.
    Where the nearest point is unique any tree finds it, so the (cheaper, or already built)
    unbalanced tree answers with its two nearest and only exact ties ask the balanced one."""
    d, nn = (pointcloud.kdtree(grid) if tree is None else tree).query(query, k=2, distance_upper_bound=radius)
    out = np.full(len(query), -1)
    ok = np.isfinite(d[:, 0])
    out[ok] = grid_labels[nn[ok, 0]]
    tie = np.flatnonzero(ok & (d[:, 0] == d[:, 1]))
    if len(tie):
        _, nn = cKDTree(grid).query(query[tie], distance_upper_bound=radius)
        out[tie] = grid_labels[nn]
    return out


def _grid_radius(z: np.ndarray, fx: float, radius: float, stride: int) -> float:
    """The clustering radius for grid points at depths z (N,): `radius`, grown to 1.5 sample
    spacings at the 90th percentile depth. The percentile (a partial sort) is only needed
    when even the farthest point would grow it (rounding is monotonic: a smaller depth gives
    a spacing no larger)."""
    if 1.5 * (stride * float(z.max()) / fx) <= radius:
        return radius
    return max(radius, 1.5 * (stride * float(np.percentile(z, 90)) / fx))


def _adjacent_labels(v: np.ndarray, u: np.ndarray, pts: np.ndarray, on_grid: np.ndarray, labels: np.ndarray,
                     off: np.ndarray, stride: int, radius: float) -> np.ndarray:
    """Labels the off-grid pixels `off` (indices into v, u, pts) that one of the four grid pixels
    around them (rows and columns at multiples of stride) settles, in place in `labels`; returns
    which of `off` were labelled.

    Exactly the nearest-labelled-grid-point rule, without a search: a labelled grid point g at
    distance d < radius / 2 from a pixel p is within the radius, and every grid point of another
    cluster lies more than `radius` from g (else the two would be connected), so more than
    radius - d > d from p: the nearest labelled grid point (and every tie) has g's label. (0.49
    instead of 1/2 keeps rounding out of the argument.) On smooth surfaces that is nearly every
    pixel; those at depth edges are left to the tree query."""
    # Pixel -> index of its labelled grid point; the origin one stride before the first pixel
    # so that every pixel's grid rows and columns fall inside.
    # A flat index image (one gather per look-up instead of a row and a column).
    v0, u0 = v.min() - stride, u.min() - stride
    width = u.max() - u0 + stride + 1
    index = np.full((v.max() - v0 + stride + 1) * width, -1, np.intp)
    grid = np.flatnonzero(on_grid & (labels >= 0))
    index[(v[grid] - v0) * width + (u[grid] - u0)] = grid
    vo, uo = v[off], u[off]
    cell = (vo - vo % stride - v0) * width + (uo - uo % stride - u0)
    xyz = np.ascontiguousarray(pts.T)  # one contiguous array per coordinate: cheap gathers
    limit = (0.49 * radius) ** 2
    done = np.zeros(len(off), bool)
    todo = np.arange(len(off))
    for step in (0, stride, stride * width, stride * width + stride):  # (0, 0), (0, s), (s, 0), (s, s)
        g = index[cell[todo] + step]
        has = g >= 0
        todo, g = todo[has], g[has]
        p = off[todo]
        d2 = (xyz[0, g] - xyz[0, p]) ** 2 + (xyz[1, g] - xyz[1, p]) ** 2 + (xyz[2, g] - xyz[2, p]) ** 2
        ok = d2 < limit
        labels[p[ok]] = labels[g[ok]]
        done[todo[ok]] = True
        todo = np.flatnonzero(~done)
    return done
