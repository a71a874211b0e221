"""The turn model: a small classifier of which quarter turn makes an object upright in its crop.

    python -m training.orientation train --class chair --train DIR [DIR ...] --val DIR --out RUN \
        [--steps 1500] [--init-from KEYPOINT_CHECKPOINT.pt] [--input-size 128]
    python -m training.orientation evaluate --model RUN/last.pt|MODEL.onnx --val DIR
    python -m export.turns --checkpoint RUN/last.pt --out MODEL.onnx   (the ONNX file and its card)

Why: a lying object is the keypoint networks' largest single loss (docs/training.md, the turn model),
and turned upright by the right multiple of 90 degrees it becomes a view they know. The label
of a crop is `training.transforms.upright_turn` (from the 3D labels). Training turns every crop
by a random quarter turn q (and mirrors half of them), so all four classes are seen equally
and from every object, upright or not: the target is then (turn - q) mod 4, and a mirror
makes a counter-clockwise turn a clockwise one.

The network is torchvision's MobileNetV3-Small features, global average pooling and one linear
layer to 4 logits, on a square crop of the box's longer side (runtime.edge.orientation, which runs
the exported model without torch). `--init-from` starts the features from a keypoint
checkpoint's backbone (trained on the same class). Checkpoints are written atomically; a run
resumes from RUN/last.pt.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset
from torchvision.models import mobilenet_v3_small
from tqdm import tqdm

from runtime.edge.orientation import NUM_TURNS
from edgemap.topdown import crop_affine
from training.data import EpochConcat, TopDownDataset, make_loader
from training.transforms import IMAGENET_MEAN, IMAGENET_STD, AugmentConfig, CropConfig, normalize, photometric

MAX_UPRIGHT_TILT_DEG = 20.0


class TurnNet(nn.Module):
    """(N, 3, S, S) normalised RGB -> (N, 4) turn logits."""

    def __init__(self):
        super().__init__()
        self.backbone = mobilenet_v3_small().features
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(self.backbone[-1].out_channels, NUM_TURNS)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.pool(self.backbone(x)), 1))


class TurnDataset(Dataset):
    """Square crops of one dataset split's annotations with their turn labels.

    augment=None: the crop as the runtime makes it (no turn, no mirror); else a random quarter
    turn, mirror, small rotation, scale and shift, and the keypoint trainer's photometric pipeline.
    """

    def __init__(self, root: Path, split: str, cls: str, size: int, augment: AugmentConfig | None, seed: int = 0,
                 padding: float = 1.25):
        crop = CropConfig(size, size, padding)
        self.base = TopDownDataset(root / "annotations" / f"{split}.json", root / "images" / split, cls, crop,
                                   codec=None, min_keypoints=0, turns="label")
        self.size, self.padding, self.augment, self.seed = size, padding, augment, seed
        self._photometric = photometric(augment) if augment else None
        self.labels = self.base.turns
        self.tilts = np.array([tilt or 0.0 for tilt in self._tilts()])

    def _tilts(self):
        from training.evaluate import tilt_deg

        return [tilt_deg(a, self.base.coco.imgs[a["image_id"]]) for a in self.base.anns]

    def __len__(self) -> int:
        return len(self.base.anns)

    def __getitem__(self, index: int) -> dict:
        # Epoch-keyed index (training.data.EpochKeyedSampler): sample i of pass e draws from (seed, e, i).
        epoch, index = divmod(int(index), len(self.base.anns))
        ann = self.base.anns[index]
        image = self.base.read_image(ann["image_id"])
        x, y, w, h = (float(v) for v in ann["bbox"])
        center, side = np.array([x + w / 2 - 0.5, y + h / 2 - 0.5]), max(w, h, 1.0) * self.padding
        label, q, rot, flip = int(self.labels[index]), 0, 0.0, False
        if self.augment:
            rng = np.random.default_rng([self.seed, epoch, index])
            q = int(rng.integers(NUM_TURNS))
            a = self.augment
            center = center + rng.uniform(-a.shift, a.shift, 2) * side
            side *= rng.uniform(1 - a.scale, 1 + a.scale)
            rot = rng.uniform(-a.rotation_deg, a.rotation_deg) if rng.random() < a.rotation_prob else 0.0
            flip = bool(rng.random() < a.flip_prob)
        M = crop_affine(center, np.array([side, side]), self.size, self.size, rotation_deg=rot + 90.0 * q)
        crop = cv2.warpAffine(image, M, (self.size, self.size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        target = augmented_target(label, q, flip)
        if flip:
            crop = np.ascontiguousarray(crop[:, ::-1])
        if self._photometric is not None:
            self._photometric.set_random_seed(int(rng.integers(2 ** 31)))
            crop = self._photometric(image=crop)["image"]
        return {"image": torch.from_numpy(normalize(crop)), "target": target, "index": index}


def augmented_target(label: int, q: int, flip: bool) -> int:
    """The turn label of a crop whose label was `label` once it is turned by q more quarter
    turns and then mirrored left-right: the turn still needed is label - q, and a mirror makes
    a counter-clockwise turn a clockwise one."""
    target = (label - q) % NUM_TURNS
    return (-target) % NUM_TURNS if flip else target


def init_from_keypoints(net: TurnNet, path: str | Path, batches=None) -> None:
    """Start the features from a keypoint model's backbone: a training.train checkpoint, or an
    exported FP32 model with its card (the zoo's), read by training.onnx_import; the BatchNorms
    its exporter folded get their scale back from `batches` (the first training inputs)."""
    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"{path}: --init-from checkpoint not found")
    folded = []
    if path.suffix == ".onnx":
        from edgemap.config import CONFIG_DIR
        from training.onnx_import import rescue_checkpoint

        rescued = rescue_checkpoint(path, path.with_suffix(".json"), CONFIG_DIR / "train.yaml")
        state, folded = rescued["state_dict"], rescued["folded_batchnorms"]
    else:
        state = torch.load(path, map_location="cpu", weights_only=False).get("state_dict") or {}
    feats = {k[len("backbone."):]: v for k, v in state.items() if k.startswith("backbone.")}
    missing, unexpected = net.backbone.load_state_dict(feats, strict=False)
    if missing or unexpected:
        raise SystemExit(f"{path}: not a MobileNetV3-Small keypoint model ({len(missing)} missing, "
                         f"{len(unexpected)} unexpected backbone tensors)")
    names = [n[len("backbone."):] for n in folded if n.startswith("backbone.")]
    if names and batches is not None:
        from training.onnx_import import calibrate_folded_batchnorms

        seen = calibrate_folded_batchnorms(net.backbone, names, batches)
        print(f"initialised from {path}: {len(feats)} backbone tensors, {len(names)} folded BatchNorms "
              f"re-scaled on {seen} training crops")


@torch.no_grad()
def predict_probs(net: TurnNet, dataset: TurnDataset, batch_size: int = 64) -> np.ndarray:
    net.eval()
    out = []
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
        out.append(torch.softmax(net(batch["image"]), -1).numpy())
    return np.concatenate(out)


def turn_metrics(probs: np.ndarray, labels: np.ndarray, tilts: np.ndarray, min_prob: float = 0.5) -> dict:
    """Accuracy of the turns the runtime would take (runtime.edge.orientation.choose_turns), overall,
    on upright objects (how many are turned wrongly) and on lying ones."""
    from runtime.edge.orientation import choose_turns

    pick = choose_turns(probs, min_prob)
    up = tilts <= MAX_UPRIGHT_TILT_DEG
    ok = pick == labels

    def acc(m):
        return float(ok[m].mean()) if m.any() else None

    return {"accuracy": acc(np.ones_like(ok)), "upright_accuracy": acc(up), "lying_accuracy": acc(~up),
            "upright": int(up.sum()), "lying": int((~up).sum()), "min_prob": min_prob,
            "lying_turned": int((pick[~up] != 0).sum()), "upright_turned": int((pick[up] != 0).sum())}


def save_atomic(state: dict, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_net(path: str | Path) -> tuple[TurnNet, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("kind") != "turn":
        raise SystemExit(f"{path}: field 'kind' is {ckpt.get('kind')!r}; not a training.orientation checkpoint")
    net = TurnNet()
    net.load_state_dict(ckpt["state_dict"])
    return net.eval(), ckpt


def train(args) -> Path:
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    aug = AugmentConfig(rotation_deg=20.0, rotation_prob=0.5, occlusion_prob=0.2)
    parts = [TurnDataset(Path(r), "train", args.cls, args.input_size, aug, args.seed) for r in args.train]
    train_set = parts[0] if len(parts) == 1 else EpochConcat(parts)
    val_set = TurnDataset(Path(args.val), "val", args.cls, args.input_size, None)
    net = TurnNet()
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)

    def factor(step):  # linear warm-up, cosine to 1 %
        if step < args.warmup:
            return (step + 1) / args.warmup
        return 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * (step - args.warmup) / max(1, args.steps - args.warmup)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    step, last = 0, out / "last.pt"
    if last.is_file():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        net.load_state_dict(ckpt["state_dict"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        step = int(ckpt["step"])
        print(f"resumed from {last} at step {step}")
    loader = make_loader(train_set, args.batch_size, args.workers, shuffle=True, seed=args.seed)
    if step == 0 and args.init_from:
        from training.train import first_images

        init_from_keypoints(net, args.init_from, first_images(loader, 8))
    per_epoch = len(train_set) // args.batch_size
    bar = tqdm(total=args.steps, initial=step, desc="train turns", unit="step", dynamic_ncols=True)
    loss_fn = nn.CrossEntropyLoss()

    def save(metrics=None):
        save_atomic({"kind": "turn", "state_dict": net.state_dict(), "optimizer": opt.state_dict(),
                     "scheduler": sched.state_dict(), "step": step, "class": args.cls, "input_size": args.input_size,
                     "padding": 1.25, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                     "data": {"train": [str(r) for r in args.train], "train_annotations": len(train_set),
                              "val": str(args.val), "val_annotations": len(val_set)},
                     "metrics": metrics, "args": {k: v for k, v in vars(args).items() if k != "func"}}, last)

    while step < args.steps:
        net.train()
        loader.sampler.set_epoch(step // per_epoch, (step % per_epoch) * args.batch_size)
        for batch in loader:
            if step >= args.steps:
                break
            loss = loss_fn(net(batch["image"]), batch["target"])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
            if step % args.eval_every == 0 or step == args.steps:
                m = turn_metrics(predict_probs(net, val_set), val_set.labels, val_set.tilts)
                with open(out / "log.jsonl", "a") as f:
                    f.write(json.dumps({"step": step, "loss": loss.item(), **m}) + "\n")
                tqdm.write(f"step {step}: {json.dumps(m)}")
                save(m)
                net.train()
            elif step % 100 == 0:
                save()
    bar.close()
    return last


def evaluate_cli(args) -> dict:
    if str(args.model).endswith(".onnx"):
        from runtime.edge.orientation import TurnModel

        model = TurnModel(args.model, threads=args.threads)
        val_set = TurnDataset(Path(args.val), "val", model.card.cls, model.card.input_width, None)
        probs = np.concatenate([model.probabilities(val_set.base.read_image(a["image_id"]), [a["bbox"]])
                                for a in val_set.base.anns])
    else:
        net, ckpt = load_net(args.model)
        val_set = TurnDataset(Path(args.val), "val", ckpt["class"], int(ckpt["input_size"]), None)
        probs = predict_probs(net, val_set)
    m = turn_metrics(probs, val_set.labels, val_set.tilts, args.min_prob)
    print(json.dumps(m, indent=1))
    return m


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train a turn model")
    t.add_argument("--class", dest="cls", required=True, choices=("chair", "table"))
    t.add_argument("--train", nargs="+", required=True, help="dataset roots whose train split to train on")
    t.add_argument("--val", required=True, help="dataset root whose val split to validate on")
    t.add_argument("--out", required=True, help="run folder (resumes from its last.pt)")
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--warmup", type=int, default=50)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--input-size", type=int, default=128, help="square input side, a multiple of 32")
    t.add_argument("--init-from", default=None, help="keypoint checkpoint (.pt) or model (.onnx) of the class")
    t.add_argument("--eval-every", type=int, default=500)
    t.add_argument("--workers", type=int, default=1)
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=train)
    e = sub.add_parser("evaluate", help="turn accuracy on a val split")
    e.add_argument("--model", required=True, help="RUN/last.pt or an exported .onnx")
    e.add_argument("--val", required=True)
    e.add_argument("--min-prob", type=float, default=0.5)
    e.add_argument("--threads", type=int, default=0)
    e.set_defaults(func=evaluate_cli)
    return p


def main(argv=None):
    args = get_args_parser().parse_args(argv)
    if getattr(args, "input_size", 32) % 32:
        raise SystemExit(f"--input-size {args.input_size}: must be a multiple of 32")
    return args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])
