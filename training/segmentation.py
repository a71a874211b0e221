"""Per-pixel semantic segmentation (background, chair, table, person, and where the data has
static labels floor, wall, ceiling) for the edge sensors.

    python -m training.segmentation train    --config configs/segment.yaml [--set k=v ...] [--resume]
    python -m training.segmentation evaluate --config configs/segment.yaml [--checkpoint FILE] [--out M.json]

Evaluation: mIoU and per-class IoU on the validation split, and the box AP (pycocotools) of the
instances the runtime makes from the segmentation: per class, pixels split by Euclidean
clustering of their depth points (the edge's method), against 2D connected components.

LR-ASPP (Howard et al. 2019, torchvision's LRASPP head) on MobileNetV3-Small features with a
dilated last stage (output stride 16). Labels come from the generator's instance masks
(docs/dataset_format.md, edgemap.masks): ids 1..999 are targets of the dataset's class,
1000..1999 persons; in images whose entry says `static_labels`, 3000..3002 floor, wall and
ceiling and 3100..3999 furniture and clutter (background). Datasets without mask PNGs fall back
to their COCO segmentations.

Partial labels: an image rendered before the static classes says only which pixels are
objects and people. Its other pixels are UNKNOWN_STATIC: background or one of the static
classes, not known which. Their loss is the marginal cross-entropy, -log of the summed
probability of background and the static classes, so they still teach "no object here" while
leaving the static class open; the images with static labels teach which. The class list
(`model.classes`, the checkpoint's and the card's `classes`) is the object classes alone when no
training set has static labels (the published 4-class model's), the full edgemap.schema
SEG_CLASSES otherwise.
A data set with `format: behave` is a folder of BEHAVE sequences (scenegen recordings or the
public dataset): RecordingSegDataset, every camera frame an image. Instances are split later by the runtime's depth clustering, so only classes are learned.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset
from torchvision.models import mobilenet_v3_large, mobilenet_v3_small
from torchvision.models._utils import IntermediateLayerGetter
from torchvision.models.segmentation.lraspp import LRASPP
from tqdm import tqdm

from edgemap.config import REPO_ROOT, add_config_args, load_config, save_config
from edgemap.fileio import atomic_write_text
from edgemap.model_card import card_path, read_card_beside
from edgemap import masks
from edgemap.schema import OBJECT_SEG_CLASSES, SEG_CLASSES, STATIC_SEG_CLASSES
from training.data import EpochConcat, load_coco
from training.train import JsonlLog, save_checkpoint
from training.transforms import IMAGENET_MEAN, IMAGENET_STD, AugmentConfig, normalize, photometric

IGNORE = 255
UNKNOWN_STATIC = 254  # background or some static class, not known which (masks without static labels)


@dataclass
class SegModelConfig:
    backbone: str = "mobilenet_v3_small"
    num_classes: int = len(OBJECT_SEG_CLASSES)
    input_width: int = 320
    input_height: int = 240
    inter_channels: int = 128


class SegNet(nn.Module):
    """Image (N, 3, H, W), normalised RGB -> class logits (N, C, H, W)."""

    def __init__(self, cfg: SegModelConfig):
        super().__init__()
        self.cfg = cfg
        make = {"mobilenet_v3_small": mobilenet_v3_small, "mobilenet_v3_large": mobilenet_v3_large}[cfg.backbone]
        features = make(dilated=True).features
        # As torchvision's lraspp_mobilenet_v3_large: low = the stride-8 stage, high = the last.
        stages = [0] + [i for i, b in enumerate(features) if getattr(b, "_is_cn", False)] + [len(features) - 1]
        low, high = stages[-4], stages[-1]
        body = IntermediateLayerGetter(features, return_layers={str(low): "low", str(high): "high"})
        self.net = LRASPP(body, features[low].out_channels, features[high].out_channels, cfg.num_classes,
                          cfg.inter_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)["out"]


def semantic_labels(instance_ids: np.ndarray, target_class: int, static_labels: bool = False) -> np.ndarray:
    """(H, W) uint16 instance ids (edgemap.masks) -> (H, W) uint8 indices into SEG_CLASSES,
    IGNORE or UNKNOWN_STATIC. Without static labels every pixel that is not a target or a person
    is UNKNOWN_STATIC; with them the static ids give their classes, 0 is background and objects
    of another class (2000..2999) are IGNORE (their class is not in the mask)."""
    ids = instance_ids
    if static_labels:
        out = np.zeros(ids.shape, np.uint8)
        out[masks.in_range(ids, masks.OTHERS)] = IGNORE
        for r, seg_class in masks.STATIC_CLASSES.values():
            out[masks.in_range(ids, r)] = SEG_CLASSES.index(seg_class)
    else:
        out = np.full(ids.shape, UNKNOWN_STATIC, np.uint8)
    out[masks.is_target(ids)] = target_class
    out[masks.is_person(ids)] = SEG_CLASSES.index("person")
    return out


def class_lookup(classes) -> np.ndarray:
    """(256,) uint8: SEG_CLASSES index (or IGNORE, UNKNOWN_STATIC) -> index into `classes`, the
    model's. A model without static classes learns them, and UNKNOWN_STATIC, as background."""
    classes = list(classes)
    bg = classes.index("background")
    has_static = any(c in classes for c in STATIC_SEG_CLASSES)
    table = np.full(256, IGNORE, np.uint8)
    for i, name in enumerate(SEG_CLASSES):
        table[i] = classes.index(name) if name in classes else bg if name in STATIC_SEG_CLASSES else IGNORE
    table[UNKNOWN_STATIC] = UNKNOWN_STATIC if has_static else bg
    return table


def check_classes(classes) -> list[str]:
    classes = list(classes)
    if not classes or classes[0] != "background" or classes != [c for c in SEG_CLASSES if c in classes]:
        raise ValueError(f"segmentation config: field 'model.classes' must be names from {SEG_CLASSES} in that "
                         f"order, 'background' first, got {classes!r}")
    return classes


class _Classes:
    """The model's class list of a segmentation dataset: labels are read in SEG_CLASSES and
    mapped onto it (class_lookup). The object classes until set_classes says otherwise."""

    classes: list = list(OBJECT_SEG_CLASSES)
    _lookup = None

    def set_classes(self, classes) -> None:
        self.classes = check_classes(classes)
        self._lookup = class_lookup(self.classes)

    def to_model(self, labels: np.ndarray) -> np.ndarray:
        if self._lookup is None:
            self._lookup = class_lookup(self.classes)
        return self._lookup[labels]


class SegDataset(_Classes, Dataset):
    """Whole images resized to the network input, with per-pixel class labels (H, W) int64."""

    def __init__(self, root: str | Path, split: str, cls: str, cfg: SegModelConfig,
                 augment: AugmentConfig | None = None, seed: int = 0):
        self.root, self.split, self.cfg, self.seed = Path(root), split, cfg, seed
        self.ann_file = self.root / "annotations" / f"{split}.json"
        self.coco = load_coco(self.ann_file)
        self.target_class = SEG_CLASSES.index(cls)
        self.image_ids = sorted(self.coco.imgs)
        self.augment = augment
        self._photometric = photometric(augment) if augment else None
        self.static_labels = any(masks.has_static_labels(self.coco.imgs[i]) for i in self.image_ids)

    def __len__(self) -> int:
        return len(self.image_ids)

    def labels(self, image_id: int, shape: tuple[int, int]) -> np.ndarray:
        info = self.coco.imgs[image_id]
        mask_file = info.get("mask_file")
        path = self.root / mask_file if mask_file else self.root / "masks" / self.split / (Path(info["file_name"]).stem + ".png")
        if path.is_file():
            ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if ids is None or ids.shape[:2] != shape:
                raise ValueError(f"{path}: mask unreadable or not {shape} (image_id {image_id})")
            return semantic_labels(ids, self.target_class, masks.has_static_labels(info))
        out = np.full(shape, UNKNOWN_STATIC, np.uint8)  # any COCO file: rasterise its segmentations
        for ann in self.coco.loadAnns(self.coco.getAnnIds(imgIds=[image_id])):
            if "segmentation" in ann:
                out[self.coco.annToMask(ann) > 0] = self.target_class
        return out

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Image i: RGB (H, W, 3) uint8 and class labels (H, W) uint8."""
        image_id = self.image_ids[i]
        path = self.root / "images" / self.split / self.coco.imgs[image_id]["file_name"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{self.ann_file}: image {path} (image_id {image_id}) missing or unreadable")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return rgb, self.to_model(self.labels(image_id, rgb.shape[:2]))

    def __getitem__(self, index: int) -> dict:
        return prepare(self, index)


def prepare(ds, index: int) -> dict:
    """Item `index` (epoch * len + i) of a segmentation dataset with .read(i), .cfg, .augment,
    .seed: resized to the network input, augmented reproducibly per (seed, epoch, i)."""
    epoch, i = divmod(int(index), len(ds))
    rng = np.random.default_rng([ds.seed, epoch, i])
    rgb, labels = ds.read(i)
    size = (ds.cfg.input_width, ds.cfg.input_height)
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    if ds.augment:
        if ds.augment.scale > 0:
            rgb, labels = random_zoom(rgb, labels, 1.0 + rng.uniform(0.0, ds.augment.scale), rng)
        if rng.random() < ds.augment.flip_prob:
            rgb, labels = np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(labels[:, ::-1])
        ds._photometric.set_random_seed(int(rng.integers(2 ** 31)))
        rgb = ds._photometric(image=rgb)["image"]
    return {"image": torch.from_numpy(normalize(rgb)), "labels": torch.from_numpy(labels.astype(np.int64))}


def sequence_class(seq) -> str | None:
    """The class of a BEHAVE sequence's object: its object folder's (objects.json's folder,
    else <root>/object/<name>/, docs/formats/objects.md), else BEHAVE's category table."""
    from edgemap import behave
    from edgemap.objects import load_object

    folders = [seq.folder / o["folder"] for o in seq.objects if o.get("name") == seq.object_name and o.get("folder")]
    for folder in folders + [seq.root / "object" / seq.object_name]:
        if (folder / "object.json").is_file():
            return load_object(folder, check_mesh=False).cls
    name = seq.object_name
    return behave.CATEGORY_OF_OBJECT.get(name, name if name in SEG_CLASSES else None)


class RecordingSegDataset(_Classes, Dataset):
    """Every camera frame of BEHAVE sequences (scenegen recordings or the public dataset) with
    per-pixel class labels: recording-like views (corner cameras, several classes and seated
    people in one room) that the keypoint datasets lack. Labels: the project's instance masks
    with each instance's class from objects_gt.json; else BEHAVE's object mask with the
    sequence object's category; the person mask over both (BEHAVE's object mask is the full
    silhouette, so where the person stands in front of it the pixels are the person's); the
    static scene's ids where objects_gt.json says static_labels, UNKNOWN_STATIC elsewhere."""

    def __init__(self, root: str | Path, cfg: SegModelConfig, augment: AugmentConfig | None = None, seed: int = 0):
        from edgemap import behave

        self.root, self.cfg, self.seed, self.augment = Path(root), cfg, seed, augment
        self.ann_file = self.root  # what cards and logs name as the set's source
        self._photometric = photometric(augment) if augment else None
        self.items = []  # (sequence object's class, frame paths, camera id)
        self.static_labels = False
        for seq_dir in behave.find_sequences(self.root):
            seq = behave.load_sequence(seq_dir)
            cls = sequence_class(seq)  # once per sequence: only frames without instance masks need it
            self.items += [(cls, fp, k) for fp in seq.frames for k in sorted(seq.cameras) if fp.color[k].is_file()]
            first = next((fp.objects_gt for fp in seq.frames if fp.objects_gt is not None), None)
            self.static_labels |= first is not None and behave.load_objects_gt(first)[masks.STATIC_LABELS_KEY]
        if not self.items:
            raise ValueError(f"{self.root}: data.sets root with format behave has no colour images")

    def __len__(self) -> int:
        return len(self.items)

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        from edgemap import behave

        cls, fp, k = self.items[i]
        rgb = behave.load_color(fp.color[k])
        labels = np.full(rgb.shape[:2], UNKNOWN_STATIC, np.uint8)
        inst = behave.load_instance_mask(fp.instance_mask.get(k))
        if inst is not None and fp.objects_gt is not None:
            gt = behave.load_objects_gt(fp.objects_gt)
            if gt[masks.STATIC_LABELS_KEY]:
                labels = semantic_labels(inst, IGNORE, static_labels=True)  # targets: their class below
            for o in gt["objects"]:
                if o["class"] in SEG_CLASSES and o.get("instance_id") is not None:
                    labels[inst == int(o["instance_id"])] = SEG_CLASSES.index(o["class"])
        else:
            obj = behave.load_mask(fp.object_mask.get(k))
            if obj is not None and cls in SEG_CLASSES:
                labels[obj] = SEG_CLASSES.index(cls)
        person = behave.load_mask(fp.person_mask.get(k))
        if person is not None:
            labels[person] = SEG_CLASSES.index("person")
        if labels.shape != rgb.shape[:2]:
            raise ValueError(f"{fp.color[k]}: masks are not the colour image's size {rgb.shape[:2]}")
        return rgb, self.to_model(labels)

    def __getitem__(self, index: int) -> dict:
        return prepare(self, index)


def random_zoom(rgb: np.ndarray, labels: np.ndarray, zoom: float, rng: np.random.Generator):
    """A random window of 1/zoom of the image, resized back to the full size (objects appear
    nearer and larger); labels by nearest neighbour."""
    h, w = labels.shape
    cw, ch = int(round(w / zoom)), int(round(h / zoom))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    rgb = cv2.resize(rgb[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(labels[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_NEAREST)
    return rgb, labels


def confusion(pred: np.ndarray, labels: np.ndarray, n: int, classes=None) -> np.ndarray:
    """(n, n) confusion counts, rows = ground truth. UNKNOWN_STATIC pixels (with `classes`, the
    model's) count as background, and so does a prediction of any static class there: such an
    image says only that the pixel is no object."""
    labels, pred = labels.astype(np.int64), pred.astype(np.int64)
    unknown = labels == UNKNOWN_STATIC
    if unknown.any():
        classes = list(classes or OBJECT_SEG_CLASSES)
        bg = classes.index("background")
        merged = [i for i, c in enumerate(classes) if c in STATIC_SEG_CLASSES or c == "background"]
        labels = np.where(unknown, bg, labels)
        pred = np.where(unknown & np.isin(pred, merged), bg, pred)
    ok = labels != IGNORE
    return np.bincount(n * labels[ok] + pred[ok], minlength=n * n).reshape(n, n)


def iou_from_confusion(conf: np.ndarray, classes=None) -> dict:
    classes = list(classes or OBJECT_SEG_CLASSES)[:len(conf)]
    inter = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = {c: (float(inter[i] / union[i]) if union[i] > 0 else None) for i, c in enumerate(classes)}
    present = [v for v in iou.values() if v is not None]
    return {"mIoU": float(np.mean(present)) if present else 0.0, "IoU": iou,
            "pixel_accuracy": float(inter.sum() / max(conf.sum(), 1))}


def dataset_classes(dataset) -> list[str]:
    """The model's class list a (possibly concatenated) segmentation dataset labels in."""
    part = dataset.parts[0] if hasattr(dataset, "parts") else dataset
    return list(getattr(part, "classes", OBJECT_SEG_CLASSES))


@torch.no_grad()
def evaluate(model: nn.Module, dataset, batch_size: int = 8, workers: int = 0) -> dict:
    model.eval()
    classes = dataset_classes(dataset)
    n = len(classes)
    conf = np.zeros((n, n), np.int64)
    for batch in torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers):
        pred = model(batch["image"]).argmax(1).numpy()
        conf += confusion(pred.reshape(-1), batch["labels"].numpy().reshape(-1), n, classes)
    return iou_from_confusion(conf, classes)


class PartialCrossEntropy(nn.Module):
    """Cross-entropy (per-class `weight`, IGNORE left out) whose UNKNOWN_STATIC pixels score the
    marginal likelihood of background and the static classes: -log(sum of their
    probabilities), weighted as background. Written here: torch's losses take one class per
    pixel (or soft targets over all classes), not a set of classes that are each allowed."""

    def __init__(self, classes, weight: torch.Tensor | None = None):
        super().__init__()
        classes = list(classes)
        self.merged = [i for i, c in enumerate(classes) if c in STATIC_SEG_CLASSES or c == "background"]
        self.bg = classes.index("background")
        self.register_buffer("weight", weight if weight is not None else torch.ones(len(classes)))

    def forward(self, logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        unknown = labels == UNKNOWN_STATIC
        known = labels.masked_fill(unknown, IGNORE)
        per = nn.functional.cross_entropy(logits, known, weight=self.weight, ignore_index=IGNORE, reduction="none")
        valid = known != IGNORE
        den = self.weight[known.clamp(max=len(self.weight) - 1)][valid].sum()
        if unknown.any():
            marginal = torch.logsumexp(logits, 1) - torch.logsumexp(logits[:, self.merged], 1)
            per = per + torch.where(unknown, marginal, torch.zeros_like(marginal)) * self.weight[self.bg]
            den = den + self.weight[self.bg] * unknown.sum()
        return per.sum() / den.clamp(min=1e-12)


# ---------------------------------------------------------------- instances and box AP
INSTANCE_METHODS = ("depth_grown", "depth", "components")


def torch_probabilities(model: nn.Module, mc: SegModelConfig):
    """image RGB uint8 (H, W, 3) -> (C, H, W) class probabilities at the image size, preprocessed
    exactly as SegDataset (INTER_AREA resize, ImageNet normalisation)."""
    @torch.no_grad()
    def predict(rgb: np.ndarray) -> np.ndarray:
        h, w = rgb.shape[:2]
        x = torch.from_numpy(normalize(cv2.resize(rgb, (mc.input_width, mc.input_height), interpolation=cv2.INTER_AREA)))
        prob = torch.softmax(model.eval()(x[None]), 1)[0].numpy()
        return np.stack([cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) for p in prob])
    return predict


def instances_from_labels(labels: np.ndarray, prob: np.ndarray, depth_m: np.ndarray | None, K: np.ndarray | None,
                          method: str, radius: float = 0.05, min_pixels: int = 200,
                          T_world_cam: np.ndarray | None = None, classes=None) -> list[tuple[str, np.ndarray, float]]:
    """[(class, mask, score)] of the object classes: `depth` splits each class's pixels by
    Euclidean clustering of their 3D points (runtime.edge.segmentation.split_instances, what the edge
    runs), `depth_grown` then grows each over the depth points that touch it in 3D
    (runtime.edge.segmentation.grow_instance: thin parts the network missed; needs T_world_cam with
    the floor at world z = 0, as the generator's images have), `components` by 2D connected
    components (no depth needed). Score = mean probability over the network's pixels. classes:
    the model's (index = channel of prob; default the first C of SEG_CLASSES)."""
    from edgemap.schema import CLASSES
    from runtime.edge.segmentation import Detection2D, grow_detections, mask_box, split_instances
    from runtime.sources import Frame

    classes = list(classes or SEG_CLASSES[:len(prob)])
    out = []
    for ci, name in enumerate(classes):
        if name not in CLASSES or not (labels == ci).any():
            continue
        mask = labels == ci
        if method in ("depth", "depth_grown"):
            grow = method == "depth_grown" and T_world_cam is not None
            frame = Frame(0, 0.0, np.zeros((*labels.shape, 3), np.uint8), depth_m, K, np.zeros(5),
                          np.asarray(T_world_cam if grow else np.eye(4), float),
                          floor_world=np.array([0.0, 0.0, 1.0, 0.0]) if grow else None)
            parts = split_instances(mask, frame, radius, min_pixels)
            if grow:
                free = np.isin(labels, [i for i, c in enumerate(classes) if c not in CLASSES and c != "person"])
                dets = [Detection2D(name, mask_box(m), m, float(prob[ci][m].mean())) for m in parts]
                grown = grow_detections(dets, free, frame, radius, class_pixels={name: mask})
                out += [(d.cls, d.mask, d.score) for d in grown]
                continue
        elif method == "components":
            n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
            parts = [comp == i for i in range(1, n) if (comp == i).sum() >= min_pixels]
        else:
            raise ValueError(f"method: {method!r} is not one of {INSTANCE_METHODS}")
        out += [(name, m, float(prob[ci][m].mean())) for m in parts]
    return out


def evaluate_instances(predict, sets: list[dict], methods=INSTANCE_METHODS, radius: float = 0.05,
                       min_pixels: int = 200, max_images: int = 0, progress: bool = True) -> dict:
    """Box AP (pycocotools, iouType bbox) of the instances the segmentation gives, per method.

    sets: [{"root", "cls", "val_split"}]: their validation images and COCO boxes are pooled into
    one ground truth with both object categories, so a chair predicted in a table scene counts
    as a false positive. Boxes of instances are the boxes of their visible pixels, as the
    generator's COCO boxes are. predict: RGB image -> (C, H, W) probabilities."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval
    from edgemap.schema import CATEGORY_IDS

    gt = {"images": [], "annotations": [], "categories": [{"id": i, "name": n} for n, i in CATEGORY_IDS.items()]}
    dets = {m: [] for m in methods}
    todo = []
    for d in sets:
        if not d.get("val_split") or d.get("format") == "behave":  # box AP needs COCO boxes
            continue
        root = resolve(d["root"])
        coco = load_coco(root / "annotations" / f"{d['val_split']}.json")
        ids = sorted(coco.imgs)[:max_images or None]
        todo += [(root, d, coco, i) for i in ids]
    for new_id, (root, d, coco, img_id) in enumerate(tqdm(todo, desc="instances", disable=not progress), 1):
        info = coco.imgs[img_id]
        gt["images"].append({"id": new_id, "width": info["width"], "height": info["height"]})
        for a in coco.loadAnns(coco.getAnnIds(imgIds=[img_id])):
            gt["annotations"].append({"id": len(gt["annotations"]) + 1, "image_id": new_id, "bbox": a["bbox"],
                                      "area": a.get("area", a["bbox"][2] * a["bbox"][3]), "iscrowd": a.get("iscrowd", 0),
                                      "category_id": CATEGORY_IDS[d["cls"]]})
        bgr = cv2.imread(str(root / "images" / d["val_split"] / info["file_name"]), cv2.IMREAD_COLOR)
        prob = predict(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        labels = prob.argmax(0)
        depth = K = T_wc = None
        if info.get("depth_file") and info.get("K") is not None:
            raw = cv2.imread(str(root / info["depth_file"]), cv2.IMREAD_UNCHANGED)
            depth, K = raw.astype(np.float32) / 1000.0, np.asarray(info["K"], float)
        if info.get("T_world_cam") is not None:
            T_wc = np.asarray(info["T_world_cam"], float).reshape(4, 4)
        for m in methods:
            if m.startswith("depth") and depth is None or m == "depth_grown" and T_wc is None:
                continue
            for name, mask, score in instances_from_labels(labels, prob, depth, K, m, radius, min_pixels, T_wc):
                ys, xs = np.nonzero(mask)
                box = [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
                dets[m].append({"image_id": new_id, "category_id": CATEGORY_IDS[name], "bbox": box, "score": score})
    coco_gt = COCO()
    coco_gt.dataset = gt
    coco_gt.createIndex()
    out = {"images": len(gt["images"]), "gt_boxes": len(gt["annotations"]), "cluster_radius_m": radius,
           "min_pixels": min_pixels}
    for m, res in dets.items():
        if not res:
            out[m] = {"box_AP": 0.0, "detections": 0}
            continue
        ev = COCOeval(coco_gt, coco_gt.loadRes(res), "bbox")
        ev.evaluate(), ev.accumulate(), ev.summarize()
        per_class = {}
        for k, cid in enumerate(ev.params.catIds):
            p = ev.eval["precision"][0, :, k, 0, -1]  # IoU 0.5, all areas, 100 dets
            p50 = p[p > -1]
            allp = ev.eval["precision"][:, :, k, 0, -1]
            per_class[{v: n for n, v in CATEGORY_IDS.items()}[cid]] = {
                "box_AP": float(allp[allp > -1].mean()) if (allp > -1).any() else 0.0,
                "box_AP50": float(p50.mean()) if len(p50) else 0.0}
        out[m] = {"box_AP": float(ev.stats[0]), "box_AP50": float(ev.stats[1]), "box_AP75": float(ev.stats[2]),
                  "AR100": float(ev.stats[8]), "detections": len(res), "per_class": per_class}
    return out


def resolve(p) -> Path:
    p = Path(p)
    return p if p.is_absolute() else REPO_ROOT / p


def make_set(d: dict, split_key: str, mc: SegModelConfig, aug: AugmentConfig | None, seed: int, classes=None):
    """The dataset of one data.sets entry for `split_key` (train_split or val_split), labelled
    in `classes` (the model's; default the object classes)."""
    if d.get("format") == "behave":
        ds = RecordingSegDataset(resolve(d["root"]), mc, aug, seed)
    else:
        ds = SegDataset(resolve(d["root"]), d[split_key], d["cls"], mc, aug, seed)
    if classes is not None:
        ds.set_classes(classes)
    return ds


def model_classes(cfg: dict, train_sets: list) -> list[str]:
    """`model.classes`, else (null) the object classes, plus the static ones when some training
    set has static labels."""
    given = cfg["model"].get("classes")
    if given:
        return check_classes(given)
    return list(SEG_CLASSES if any(getattr(s, "static_labels", False) for s in train_sets) else OBJECT_SEG_CLASSES)


def build(cfg: dict, split_key: str, augment: bool, classes=None):
    """(model config, the split's dataset, the class list). classes: the model's (default: from
    the config and the data, model_classes)."""
    aug = AugmentConfig(**cfg["augment"]) if augment else None
    fields = {k: v for k, v in cfg["model"].items() if k in SegModelConfig.__dataclass_fields__ and k != "num_classes"}
    mc = SegModelConfig(**fields)
    # A set without this split (val_split: null, e.g. extra training renders) is left out of it.
    sets = [make_set(d, split_key, mc, aug, int(cfg["seed"])) for d in cfg["data"]["sets"] if d.get(split_key)]
    if not sets:
        raise SystemExit(f"data.sets: no set has a {split_key}")
    classes = list(classes) if classes is not None else model_classes(cfg, sets)
    n = cfg["model"].get("num_classes")
    if n is not None and int(n) != len(classes):
        raise ValueError(f"segmentation config: field 'model.num_classes' is {n}, the classes are {len(classes)} "
                         f"({', '.join(classes)}); set it to null (it follows model.classes and the data)")
    mc.num_classes = len(classes)
    for ds in sets:
        ds.set_classes(classes)
    return mc, sets[0] if len(sets) == 1 else EpochConcat(sets), classes


def class_weights(cfg: dict, num_classes: int, classes=None) -> torch.Tensor | None:
    """`loss.class_weights` as the cross-entropy's per-class weights (None: unweighted).

    Chairs in the corner cameras' views are a few hundred pixels of a 170k-pixel frame; an
    unweighted loss is met best by calling most of them background (a class-weighted
    loss measured no better than the runtime's prior shift `segmenter.class_weights`)."""
    w = (cfg.get("loss") or {}).get("class_weights")
    if w is None:
        return None
    classes = list(classes or OBJECT_SEG_CLASSES[:num_classes])

    def positive(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0

    if isinstance(w, dict):  # {class: weight}, the rest 1: the same config for any class list
        bad = [k for k, x in w.items() if k not in SEG_CLASSES or not positive(x)]
        if bad:
            raise ValueError(f"segmentation config: loss.class_weights.{bad[0]}: must be a class of {SEG_CLASSES} "
                             f"with a positive weight, got {w[bad[0]]!r}")
        return torch.tensor([float(w.get(c, 1.0)) for c in classes])
    if not isinstance(w, (list, tuple)) or len(w) != num_classes or not all(positive(x) for x in w):
        raise ValueError(f"segmentation config: loss.class_weights must be {num_classes} positive numbers "
                         f"(one per class: {', '.join(classes)}) or a mapping {{class: weight}}, got {w!r}")
    return torch.tensor([float(x) for x in w])


def train(args) -> dict:
    from training.data import EpochKeyedSampler

    cfg = load_config(args.config, args.overrides)
    torch.set_flush_denormal(True)  # denormal floats are many times slower on CPUs
    torch.manual_seed(int(cfg["seed"]))
    out = resolve(cfg["output"]["dir"]) / cfg["name"]
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out)
    mc, train_set, classes = build(cfg, "train_split", augment=True)
    _, val_set, _ = build(cfg, "val_split", augment=False, classes=classes)
    print(f"classes: {', '.join(classes)}")
    o, s = cfg["optim"], cfg["schedule"]
    base = torch.utils.data.DistributedSampler(train_set, num_replicas=1, rank=0, shuffle=True, seed=int(cfg["seed"]))
    sampler = EpochKeyedSampler(base, len(train_set))
    workers = int(cfg["data"]["workers"])
    loader = torch.utils.data.DataLoader(train_set, batch_size=int(o["batch_size"]), sampler=sampler, drop_last=True,
                                         num_workers=workers, persistent_workers=workers > 0)
    model = SegNet(mc)
    if cfg["model"].get("init_from") and not (args.resume and (out / "last.pt").is_file()):
        # Warm start from an earlier run (e.g. before more data was rendered); optimizer and
        # schedule start afresh.
        print(warm_start(model, classes, resolve(cfg["model"]["init_from"]), loader))
    opt = torch.optim.AdamW(model.parameters(), lr=float(o["lr"]), weight_decay=float(o["weight_decay"]))
    steps_per_epoch = max(len(loader), 1)
    total = steps_per_epoch * int(s["epochs"])
    stop = min(total, int(s["max_steps"]) or total)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=float(o["lr"]), total_steps=total, pct_start=0.1)
    step, metrics, last = 0, {}, out / "last.pt"
    if args.resume and last.is_file():
        ck = torch.load(last, weights_only=False)
        if list(ck.get("classes") or OBJECT_SEG_CLASSES) != list(classes):
            raise SystemExit(f"{last}: field 'classes' is {ck.get('classes')}, this run's data and config give "
                             f"{classes}; set model.classes to the run's or start a new run")
        model.load_state_dict(ck["state_dict"]), opt.load_state_dict(ck["optimizer"]), sched.load_state_dict(ck["scheduler"])
        step, metrics = ck["step"], ck.get("metrics", {})
    log = JsonlLog(out / "log.jsonl", True)
    lossf = PartialCrossEntropy(classes, class_weights(cfg, mc.num_classes, classes))
    bar = tqdm(total=stop, initial=step, desc="segmentation", unit="step")
    while step < stop:
        epoch, done = divmod(step, steps_per_epoch)
        sampler.set_epoch(epoch, skip=done * int(o["batch_size"]))
        model.train()
        t0, seen = time.perf_counter(), 0
        for batch in loader:
            if step >= stop:
                break
            loss = lossf(model(batch["image"]), batch["labels"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step, seen = step + 1, seen + len(batch["image"])
            bar.update(1)
            bar.set_postfix(epoch=epoch, loss=f"{loss.item():.3f}")
            log.write(kind="train", step=step, epoch=epoch, loss=loss.item(),
                      images_per_s=seen / (time.perf_counter() - t0))
        every = int(s.get("eval_every_epochs", 1)) * steps_per_epoch
        if step % every == 0 or step >= stop:  # validation costs about as much as a few epochs' steps
            metrics = evaluate(model, val_set)
            log.write(kind="val", step=step, epoch=epoch, **metrics)
            bar.write(f"epoch {epoch} step {step}: val mIoU {metrics['mIoU']:.4f}")
        save_checkpoint({"model_config": asdict(mc), "state_dict": model.state_dict(), "optimizer": opt.state_dict(),
                         "scheduler": sched.state_dict(), "step": step, "epoch": epoch, "config": cfg,
                         "classes": list(classes), "metrics": metrics,
                         "preprocess": {"color_order": "RGB", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                                        "resize": "whole image to input size (cv2.INTER_AREA)"}}, last)
    bar.close()
    return metrics


def source_classes(src: Path) -> list[str]:
    """The class list of a warm start's source: a checkpoint's `classes`, an ONNX file's card's
    (the object classes where neither says: files written before the list was recorded)."""
    if src.suffix == ".onnx":
        classes = read_card_beside(src).get("classes") if card_path(src).is_file() else None
    else:
        classes = torch.load(src, map_location="cpu", weights_only=False).get("classes")
    return check_classes(classes or OBJECT_SEG_CLASSES)


def warm_start(model: SegNet, classes: list[str], src: Path, loader) -> str:
    """Initialise `model` (of `classes`) from a checkpoint or an exported FP32 ONNX file (the
    zoo's; training.onnx_import, its folded BatchNorms re-scaled on the first batches of
    `loader`). A source with other classes (the published 4-class model for a model with the
    static classes) is loaded into a model of its own classes first; then every weight is
    copied, the classifier's rows by class name, and the static classes it lacks start as
    copies of its background row (expand_classes)."""
    have = source_classes(src)
    mc = model.cfg
    target = model if have == list(classes) else SegNet(SegModelConfig(**{**asdict(mc), "num_classes": len(have)}))
    if src.suffix == ".onnx":
        from training import onnx_import

        batches = (b["image"] for _, b in zip(range(8), loader))
        line = onnx_import.warm_start(target, src, (mc.input_height, mc.input_width), batches)
    else:
        target.load_state_dict(torch.load(src, map_location="cpu", weights_only=False)["state_dict"])
        line = f"initialised from {src}"
    if target is model:
        return line
    copied = expand_classes(target, model, have, list(classes))
    new = [c for c in classes if c not in have]
    return f"{line} ({', '.join(have)}); classifier rows copied for {', '.join(copied)}" + \
        (f"; {', '.join(new)} start from the background row" if new else "")


def expand_classes(src: SegNet, dst: SegNet, src_classes: list[str], dst_classes: list[str]) -> list[str]:
    """Copy src's weights into dst: equal shapes whole, the per-class tensors (the classifier's
    output rows) row by class name. A static class src lacks starts as a copy of src's
    background row: the pixels it will take were background there, and with equal logits the
    argmax keeps background (the lower index), so before training the expanded model labels
    every pixel as src does (fresh random rows measured worse: they outvote background at
    once). Returns the classes copied by name."""
    common = [c for c in dst_classes if c in src_classes]
    pairs = [(dst_classes.index(c), src_classes.index(c if c in src_classes else "background"))
             for c in dst_classes if c in src_classes or c in STATIC_SEG_CLASSES]
    rows_dst = torch.tensor([d for d, _ in pairs])
    rows_src = torch.tensor([s for _, s in pairs])
    theirs = src.state_dict()
    with torch.no_grad():
        for name, t in dst.state_dict().items():
            s = theirs[name]
            if s.shape == t.shape:
                t.copy_(s)
            elif s.shape[1:] == t.shape[1:] and s.shape[0] == len(src_classes) and t.shape[0] == len(dst_classes):
                t[rows_dst] = s[rows_src]
            else:
                raise ValueError(f"warm start: {name} is {tuple(s.shape)} in the source, {tuple(t.shape)} here; "
                                 "the architecture differs (model.backbone / model.inter_channels)")
    return common


def load_seg_checkpoint(path) -> tuple[SegNet, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = SegNet(SegModelConfig(**ck["model_config"]))
    model.load_state_dict(ck["state_dict"])
    return model.eval(), ck


def load_seg_onnx(path: Path, model_cfg: dict) -> tuple[SegNet, dict]:
    """An exported FP32 segmentation model (the zoo's) as a SegNet in eval mode: its weights by
    training.onnx_import (eval mode is exact: folded BatchNorms become identity plus bias), the
    architecture from model_cfg (the config's model.*), the input size from the model's card
    when it has one (the zoo exports at another size than training's)."""
    from training import onnx_import

    fields = {k: v for k, v in model_cfg.items() if k in SegModelConfig.__dataclass_fields__ and v is not None}
    if card_path(path).is_file():
        c = read_card_beside(path)
        fields.update({k: int(c[k]) for k in ("input_width", "input_height") if k in c})
        if isinstance(c.get("classes"), list):
            fields["num_classes"] = len(c["classes"])
    mc = SegModelConfig(**fields)
    model = SegNet(mc)
    onnx_import.load_onnx_weights(model, path, torch.zeros(1, 3, mc.input_height, mc.input_width))
    return model.eval(), {"model_config": asdict(mc)}


def evaluate_cli(args) -> dict:
    cfg = load_config(args.config, args.overrides)
    ckpt = Path(args.checkpoint) if args.checkpoint else resolve(cfg["output"]["dir"]) / cfg["name"] / "last.pt"
    if not ckpt.is_file():
        raise SystemExit(f"{ckpt}: checkpoint not found")
    if ckpt.suffix == ".onnx":
        model, ck = load_seg_onnx(ckpt, cfg["model"])
    else:
        model, ck = load_seg_checkpoint(ckpt)
    cfg["model"] = dict(ck["model_config"])
    classes = ck.get("classes") or (read_card_beside(ckpt).get("classes") if card_path(ckpt).is_file() else None)
    _, val_set, _ = build(cfg, "val_split", augment=False, classes=check_classes(classes or OBJECT_SEG_CLASSES))
    metrics = evaluate(model, val_set)
    print(f"mIoU {metrics['mIoU']:.4f}  pixel accuracy {metrics['pixel_accuracy']:.4f}")
    for c, v in metrics["IoU"].items():
        print(f"  {c:12s} {'-' if v is None else f'{v:.4f}'}")
    if not args.no_instances:
        mc = SegModelConfig(**ck["model_config"])
        metrics["instances"] = evaluate_instances(torch_probabilities(model, mc), cfg["data"]["sets"],
                                                  max_images=args.max_images)
        for m in INSTANCE_METHODS:
            r = metrics["instances"].get(m, {})
            print(f"instances by {m:10s}: box AP {r.get('box_AP', 0):.4f}  AP50 {r.get('box_AP50', 0):.4f}  "
                  f"{r.get('detections', 0)} detections for {metrics['instances']['gt_boxes']} boxes")
    if args.out:
        atomic_write_text(args.out, json.dumps(metrics, indent=1))
    return metrics


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["train", "evaluate"])
    add_config_args(p, "segment.yaml")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--checkpoint", default=None, help="evaluate: checkpoint, or an exported FP32 .onnx (default: the run's last.pt)")
    p.add_argument("--out", default=None, help="evaluate: write the metrics JSON here")
    p.add_argument("--no-instances", action="store_true", help="evaluate: skip the instance box AP")
    p.add_argument("--max-images", type=int, default=0, help="evaluate: box AP on the first N images of each set")
    return p


def main(args) -> dict:
    if os.environ.get("WORLD_SIZE", "1") != "1":
        raise SystemExit("training.segmentation runs in one process")
    return train(args) if args.command == "train" else evaluate_cli(args)


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
