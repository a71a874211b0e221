"""Top-down keypoint data from any standard COCO keypoints file (pycocotools).

One sample is one annotation: the box is cropped with an affine warp to the network input,
augmented (training), normalised, and encoded into heatmaps with the shared codec. Fields the
project's generator adds (T_cam_object, symmetry, ...) are used when present, never required.

Random draws: sample i of pass e draws from `np.random.default_rng([seed, e, i])`. The pass
number reaches the worker processes through the index itself (`EpochKeyedSampler` yields
e * N + i), which keeps persistent workers deterministic without shared state.
"""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import torch
from pycocotools.coco import COCO
from torch.utils.data import Dataset, Sampler

from edgemap.schema import ClassSchema, class_schema
from edgemap.topdown import box_center_size, crop_affine
from scenegen.coco import DatasetError, load_annotations, useful  # noqa: F401  (DatasetError re-exported)
from training.codec import HeatmapCodec
from training.transforms import (AugmentConfig, CropConfig, apply_affine, draw_geometry, flip_keypoints,
                                 labelled_frame, normalize, photometric, relabel_after_flip, upright_turn)


def load_coco(ann_file: str | Path) -> COCO:
    """Load a COCO file quietly; add `area` from the box where a file lacks it (pycocotools'
    keypoint evaluation needs it)."""
    path = Path(ann_file)
    data = load_annotations(path)  # the dataset format's one reader: file and list checks
    for i, ann in enumerate(data["annotations"]):
        for key in ("image_id", "category_id", "bbox", "keypoints"):
            if key not in ann:
                raise DatasetError(f"{path}: field 'annotations[{i}].{key}' missing")
        if len(ann["bbox"]) != 4:
            raise DatasetError(f"{path}: field 'annotations[{i}].bbox' must be [x, y, w, h]")
        ann.setdefault("area", float(ann["bbox"][2] * ann["bbox"][3]))
        ann.setdefault("iscrowd", 0)
        ann.setdefault("num_keypoints", int(sum(v > 0 for v in ann["keypoints"][2::3])))
        ann.setdefault("id", i + 1)
    coco = COCO()
    coco.dataset = data
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def find_category(coco: COCO, schema: ClassSchema, source: str = "annotations") -> int:
    """The category id of `schema`'s class: by name, else the only category with K keypoints."""
    cats = coco.loadCats(coco.getCatIds())
    named = [c for c in cats if c.get("name") == schema.name]
    if not named:
        named = [c for c in cats if len(c.get("keypoints", [])) == schema.num_keypoints]
        if len(named) != 1:
            raise DatasetError(f"{source}: field 'categories': no category named {schema.name!r}")
    cat = named[0]
    names = cat.get("keypoints")
    if names and list(names) != list(schema.keypoints):
        raise DatasetError(f"{source}: field 'categories[{cat['id']}].keypoints' is {names}, "
                           f"expected {list(schema.keypoints)} (spec order)")
    return int(cat["id"])


class TopDownDataset(Dataset):
    """Crops (3, H, W) float32, heatmaps (K, h, w), target weights (K,), crop metadata and the
    labellings the object's symmetry makes equivalent (`label_perms`, (4, K))."""

    def __init__(self, ann_file, images_dir, cls: str, crop: CropConfig, codec: HeatmapCodec,
                 augment: AugmentConfig | None = None, seed: int = 0, min_keypoints: int = 1,
                 mean=None, std=None, turns: str = "none", min_box_px: float = 2.0):
        self.ann_file, self.images_dir = str(ann_file), Path(images_dir)
        self.schema = class_schema(cls)
        self.coco = load_coco(ann_file)
        self.category_id = find_category(self.coco, self.schema, self.ann_file)
        ann_ids = self.coco.getAnnIds(catIds=[self.category_id], iscrowd=False)
        # The samples kept are the useful crops the generator's benchmark counts (scenegen.bench).
        self.anns = [a for a in self.coco.loadAnns(ann_ids) if useful(a, min_keypoints, min_box_px)]
        if not self.anns:
            raise DatasetError(f"{ann_file}: field 'annotations': no usable {cls} annotations")
        self.crop, self.codec, self.augment, self.seed = crop, codec, augment, seed
        self.mean, self.std = mean, std
        self._photometric = photometric(augment) if augment else None
        self._symmetry_cache: dict[str, str | None] = {}
        self.turns = self.label_turns() if turns == "label" else np.zeros(len(self.anns), int)
        if turns not in ("none", "label"):
            raise ValueError(f"{ann_file}: turns must be 'none' or 'label', got {turns!r}")

    def label_turns(self) -> np.ndarray:
        """(N,) the quarter turns that make each object upright in its crop (`upright_turn`),
        from the 3D labels; 0 where an annotation has none."""
        turns = [upright_turn(a, self.coco.imgs[a["image_id"]], self.schema) for a in self.anns]
        return np.array([t or 0 for t in turns], int)

    def __len__(self) -> int:
        return len(self.anns)

    def _symmetry(self, ann: dict) -> str:
        """The object's symmetry: the annotation's `symmetry`, else its object folder's
        object.json (read once per folder), else chairs none and tables yaw2."""
        if "symmetry" in ann:
            return ann["symmetry"]
        folder = ann.get("object_folder")
        if folder:
            if folder not in self._symmetry_cache:
                try:
                    self._symmetry_cache[folder] = json.loads((Path(folder) / "object.json").read_text())["symmetry"]
                except (OSError, ValueError, KeyError):
                    self._symmetry_cache[folder] = None
            if self._symmetry_cache[folder]:
                return self._symmetry_cache[folder]
        return "yaw2" if self.schema.name == "table" else "none"

    def label_permutations(self, ann: dict) -> np.ndarray:
        """(4, K) the labellings of the annotation's symmetry group (identity rows for chairs):
        what a symmetry-aware loss and evaluation take the best of."""
        return self.schema.symmetry_permutations(self._symmetry(ann))

    def image_path(self, image_id: int) -> Path:
        info = self.coco.imgs[image_id]
        return self.images_dir / info["file_name"]

    def read_image(self, image_id: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        path = self.image_path(image_id)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise DatasetError(f"{self.ann_file}: image {path} (image_id {image_id}) missing or unreadable")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def keypoints(self, ann: dict) -> np.ndarray:
        kp = np.asarray(ann["keypoints"], np.float64).reshape(-1, 3)
        if len(kp) != self.schema.num_keypoints:
            raise DatasetError(f"{self.ann_file}: field 'annotations[id={ann['id']}].keypoints' has "
                               f"{len(kp)} points, class {self.schema.name} needs {self.schema.num_keypoints}")
        return kp

    def __getitem__(self, index: int) -> dict:
        n = len(self.anns)
        epoch, i = divmod(int(index), n)
        ann = self.anns[i]
        rng = np.random.default_rng([self.seed, epoch, i])
        image = self.read_image(ann["image_id"])
        kp = self.keypoints(ann)
        turn = int(self.turns[i])
        center, size = box_center_size(ann["bbox"], self.crop, turn)
        rotation, flip = 0.0, False
        if self.augment:
            g = draw_geometry(center, size, self.augment, rng)
            center, size, rotation, flip = g.center, g.size, g.rotation_deg, g.flip
        rotation += 90.0 * turn
        W, H = self.crop.input_width, self.crop.input_height
        M = crop_affine(center, size, W, H, rotation_deg=rotation)
        crop = cv2.warpAffine(image, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        kp_crop = kp.copy()
        kp_crop[:, :2] = apply_affine(M, kp[:, :2])
        kp_crop[kp[:, 2] <= 0] = 0
        if flip:
            crop = np.ascontiguousarray(crop[:, ::-1])
            kp_crop = flip_keypoints(kp_crop, W, self.schema)
            kp_crop = relabel_after_flip(kp_crop, self.schema, self._symmetry(ann), labelled_frame(ann, self.schema))
        if self._photometric is not None:
            self._photometric.set_random_seed(int(rng.integers(2 ** 31)))
            crop = self._photometric(image=crop)["image"]
        heatmaps, weights = self.codec.encode(kp_crop)
        norm = {} if self.mean is None else {"mean": self.mean, "std": self.std}
        return {
            "image": torch.from_numpy(normalize(crop, **norm)),
            "heatmaps": torch.from_numpy(heatmaps),
            "weights": torch.from_numpy(weights),
            "affine": torch.from_numpy(M.astype(np.float64)),
            "ann_index": i,
            "label_perms": torch.from_numpy(self.label_permutations(ann)),
        }


class EpochConcat(Dataset):
    """Several epoch-keyed datasets as one (datasets rendered in separate runs, or of classes).

    torch's ConcatDataset cannot take EpochKeyedSampler's indices (epoch * N + i). Here item i
    of pass e goes to the part that holds it with that part's own epoch-keyed index, so
    augmentation stays reproducible.
    """

    def __init__(self, parts: list):
        if not parts:
            raise DatasetError("EpochConcat: no datasets given")
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.schema = getattr(parts[0], "schema", None)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def num_images(self) -> int:
        return sum(len(p.coco.imgs) for p in self.parts)

    def __getitem__(self, index: int) -> dict:
        epoch, i = divmod(int(index), len(self))
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        part = self.parts[k]
        item = part[epoch * len(part) + (i - int(self.offsets[k]))]
        if "ann_index" in item:
            item["ann_index"] = i
        return item


class EpochKeyedSampler(Sampler):
    """Wraps a sampler over N items; yields epoch * N + i so workers know the pass number.

    `set_epoch(e, skip)` also drops the first `skip` items of the pass, so a resumed run
    continues mid-epoch with exactly the batches it had not seen.
    """

    def __init__(self, base: Sampler, size: int):
        self.base, self.size, self.epoch, self.skip = base, size, 0, 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip
        if hasattr(self.base, "set_epoch"):
            self.base.set_epoch(epoch)

    def __iter__(self):
        offset = self.epoch * self.size
        return (offset + int(i) for n, i in enumerate(self.base) if n >= self.skip)

    def __len__(self) -> int:
        return max(len(self.base) - self.skip, 0)


def make_loader(dataset: TopDownDataset, batch_size: int, workers: int, shuffle: bool, seed: int,
                distributed: bool = False, drop_last: bool = True) -> torch.utils.data.DataLoader:
    """DataLoader with persistent workers and an EpochKeyedSampler (call loader.sampler.set_epoch).

    The order of pass e is a permutation drawn from (seed, e) (DistributedSampler, one replica
    when not distributed), so a resumed run sees the same order.
    """
    kw = {} if distributed else {"num_replicas": 1, "rank": 0}
    base = torch.utils.data.DistributedSampler(dataset, shuffle=shuffle, seed=seed,
                                               drop_last=drop_last and distributed, **kw)
    sampler = EpochKeyedSampler(base, len(dataset))
    kwargs = dict(num_workers=workers, persistent_workers=workers > 0, pin_memory=torch.cuda.is_available())
    if workers > 0:
        kwargs["prefetch_factor"] = 4
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, sampler=sampler,
                                       drop_last=drop_last and len(dataset) >= batch_size, **kwargs)
