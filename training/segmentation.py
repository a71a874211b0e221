"""Per-pixel semantic segmentation (background, chair, table, person) for the edge sensors.

    python -m training.segmentation train    --config configs/segment.yaml [--set k=v ...] [--resume]
    python -m training.segmentation evaluate --config configs/segment.yaml [--checkpoint FILE]

LR-ASPP (Howard et al. 2019, torchvision's LRASPP head) on MobileNetV3-Small features with a
dilated last stage (output stride 16). Labels come from the generator's instance masks
(docs/dataset_format.md): ids 1..999 are targets of the dataset's class, 1000..1999 persons,
0 and 2000+ background. Datasets without mask PNGs fall back to their COCO segmentations.
Instances are split later by the runtime's depth clustering, so only classes are learned.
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
from torch.utils.data import ConcatDataset, Dataset
from torchvision.models import mobilenet_v3_large, mobilenet_v3_small
from torchvision.models._utils import IntermediateLayerGetter
from torchvision.models.segmentation.lraspp import LRASPP
from tqdm import tqdm

from runtime.config import REPO_ROOT, add_config_args, load_config, save_config
from runtime.fileio import atomic_write_text
from runtime.schema import SEG_CLASSES
from training.data import load_coco
from training.train import JsonlLog, save_checkpoint
from training.transforms import IMAGENET_MEAN, IMAGENET_STD, AugmentConfig, normalize, photometric

PERSON_IDS = (1000, 2000)  # instance id range of persons in the generator's masks
IGNORE = 255


@dataclass
class SegModelConfig:
    backbone: str = "mobilenet_v3_small"
    num_classes: int = len(SEG_CLASSES)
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


def semantic_labels(instance_ids: np.ndarray, target_class: int) -> np.ndarray:
    """(H, W) uint16 instance ids -> (H, W) uint8 class indices into SEG_CLASSES."""
    out = np.zeros(instance_ids.shape, np.uint8)
    out[(instance_ids >= 1) & (instance_ids < PERSON_IDS[0])] = target_class
    out[(instance_ids >= PERSON_IDS[0]) & (instance_ids < PERSON_IDS[1])] = SEG_CLASSES.index("person")
    return out


class SegDataset(Dataset):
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
            return semantic_labels(ids, self.target_class)
        out = np.zeros(shape, np.uint8)  # any COCO file: rasterise its segmentations
        for ann in self.coco.loadAnns(self.coco.getAnnIds(imgIds=[image_id])):
            if "segmentation" in ann:
                out[self.coco.annToMask(ann) > 0] = self.target_class
        return out

    def __getitem__(self, index: int) -> dict:
        epoch, i = divmod(int(index), len(self))
        rng = np.random.default_rng([self.seed, epoch, i])
        image_id = self.image_ids[i]
        path = self.root / "images" / self.split / self.coco.imgs[image_id]["file_name"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{self.ann_file}: image {path} (image_id {image_id}) missing or unreadable")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        labels = self.labels(image_id, rgb.shape[:2])
        size = (self.cfg.input_width, self.cfg.input_height)
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
        if self.augment:
            if rng.random() < self.augment.flip_prob:
                rgb, labels = np.ascontiguousarray(rgb[:, ::-1]), np.ascontiguousarray(labels[:, ::-1])
            self._photometric.set_random_seed(int(rng.integers(2 ** 31)))
            rgb = self._photometric(image=rgb)["image"]
        return {"image": torch.from_numpy(normalize(rgb)), "labels": torch.from_numpy(labels.astype(np.int64))}


def confusion(pred: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """(n, n) confusion counts, rows = ground truth."""
    ok = labels != IGNORE
    return np.bincount(n * labels[ok].astype(np.int64) + pred[ok], minlength=n * n).reshape(n, n)


def iou_from_confusion(conf: np.ndarray) -> dict:
    inter = np.diag(conf).astype(float)
    union = conf.sum(0) + conf.sum(1) - inter
    iou = {c: (float(inter[i] / union[i]) if union[i] > 0 else None) for i, c in enumerate(SEG_CLASSES)}
    present = [v for v in iou.values() if v is not None]
    return {"mIoU": float(np.mean(present)) if present else 0.0, "IoU": iou,
            "pixel_accuracy": float(inter.sum() / max(conf.sum(), 1))}


@torch.no_grad()
def evaluate(model: nn.Module, dataset, batch_size: int = 8, workers: int = 0) -> dict:
    model.eval()
    n = len(SEG_CLASSES)
    conf = np.zeros((n, n), np.int64)
    for batch in torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers):
        pred = model(batch["image"]).argmax(1).numpy()
        conf += confusion(pred.reshape(-1), batch["labels"].numpy().reshape(-1), n)
    return iou_from_confusion(conf)


def resolve(p) -> Path:
    p = Path(p)
    return p if p.is_absolute() else REPO_ROOT / p


def build(cfg: dict, split_key: str, augment: bool):
    mc = SegModelConfig(**cfg["model"])
    aug = AugmentConfig(**cfg["augment"]) if augment else None
    sets = [SegDataset(resolve(d["root"]), d[split_key], d["cls"], mc, aug, int(cfg["seed"])) for d in cfg["data"]["sets"]]
    return mc, sets[0] if len(sets) == 1 else ConcatDataset(sets)


def train(args) -> dict:
    from training.data import EpochKeyedSampler

    cfg = load_config(args.config, args.overrides)
    torch.set_flush_denormal(True)  # denormal floats are many times slower on CPUs
    torch.manual_seed(int(cfg["seed"]))
    out = resolve(cfg["output"]["dir"]) / cfg["name"]
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out)
    mc, train_set = build(cfg, "train_split", augment=True)
    _, val_set = build(cfg, "val_split", augment=False)
    o, s = cfg["optim"], cfg["schedule"]
    base = torch.utils.data.DistributedSampler(train_set, num_replicas=1, rank=0, shuffle=True, seed=int(cfg["seed"]))
    sampler = EpochKeyedSampler(base, len(train_set))
    workers = int(cfg["data"]["workers"])
    loader = torch.utils.data.DataLoader(train_set, batch_size=int(o["batch_size"]), sampler=sampler, drop_last=True,
                                         num_workers=workers, persistent_workers=workers > 0)
    model = SegNet(mc)
    opt = torch.optim.AdamW(model.parameters(), lr=float(o["lr"]), weight_decay=float(o["weight_decay"]))
    steps_per_epoch = max(len(loader), 1)
    total = steps_per_epoch * int(s["epochs"])
    stop = min(total, int(s["max_steps"]) or total)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=float(o["lr"]), total_steps=total, pct_start=0.1)
    step, metrics, last = 0, {}, out / "last.pt"
    if args.resume and last.is_file():
        ck = torch.load(last, weights_only=False)
        model.load_state_dict(ck["state_dict"]), opt.load_state_dict(ck["optimizer"]), sched.load_state_dict(ck["scheduler"])
        step, metrics = ck["step"], ck.get("metrics", {})
    log = JsonlLog(out / "log.jsonl", True)
    lossf = nn.CrossEntropyLoss(ignore_index=IGNORE)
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
        if step % steps_per_epoch == 0 or step >= stop:
            metrics = evaluate(model, val_set)
            log.write(kind="val", step=step, epoch=epoch, **metrics)
            bar.write(f"epoch {epoch} step {step}: val mIoU {metrics['mIoU']:.4f}")
        save_checkpoint({"model_config": asdict(mc), "state_dict": model.state_dict(), "optimizer": opt.state_dict(),
                         "scheduler": sched.state_dict(), "step": step, "epoch": epoch, "config": cfg,
                         "classes": list(SEG_CLASSES), "metrics": metrics,
                         "preprocess": {"color_order": "RGB", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                                        "resize": "whole image to input size (cv2.INTER_AREA)"}}, last)
    bar.close()
    return metrics


def load_seg_checkpoint(path) -> tuple[SegNet, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = SegNet(SegModelConfig(**ck["model_config"]))
    model.load_state_dict(ck["state_dict"])
    return model.eval(), ck


def evaluate_cli(args) -> dict:
    cfg = load_config(args.config, args.overrides)
    ckpt = Path(args.checkpoint) if args.checkpoint else resolve(cfg["output"]["dir"]) / cfg["name"] / "last.pt"
    if not ckpt.is_file():
        raise SystemExit(f"{ckpt}: checkpoint not found")
    model, ck = load_seg_checkpoint(ckpt)
    cfg["model"] = ck["model_config"]
    _, val_set = build(cfg, "val_split", augment=False)
    metrics = evaluate(model, val_set)
    print(f"mIoU {metrics['mIoU']:.4f}  pixel accuracy {metrics['pixel_accuracy']:.4f}")
    for c, v in metrics["IoU"].items():
        print(f"  {c:12s} {'-' if v is None else f'{v:.4f}'}")
    if args.out:
        atomic_write_text(args.out, json.dumps(metrics, indent=1))
    return metrics


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["train", "evaluate"])
    add_config_args(p, "segment.yaml")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--checkpoint", default=None, help="evaluate: checkpoint (default: the run's last.pt)")
    p.add_argument("--out", default=None, help="evaluate: write the metrics JSON here")
    return p


def main(args) -> dict:
    if os.environ.get("WORLD_SIZE", "1") != "1":
        raise SystemExit("training.segmentation runs in one process")
    return train(args) if args.command == "train" else evaluate_cli(args)


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
