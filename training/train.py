"""Train a SimpleBaseline keypoint network on a COCO keypoints dataset.

    python -m training.train --config configs/train.yaml [--set key=value ...] [--resume]
    torchrun --nproc_per_node N -m training.train ...     # DistributedDataParallel

The run folder (output.dir/name) holds config.yaml, log.jsonl (one line per logged step and
per validation), last.pt (written atomically every output.checkpoint_every steps and at each
epoch end) and best.pt (best validation OKS AP). `--resume` continues from last.pt at the same
step, with the same data order and learning rate it would have had.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from edgemap.config import REPO_ROOT, add_config_args, load_config, save_config
from edgemap.fileio import atomic_write_text
from edgemap.schema import SCHEMA_VERSION, class_schema
from training.codec import HeatmapCodec
from training.data import EpochConcat, TopDownDataset, make_loader
from training.evaluate import evaluate, torch_predictor
from training import onnx_import, qat
from training.loss import distillation_loss, heatmap_loss, symmetry_mode
from training.model import ARCHITECTURE_FIELDS, ModelConfig, SimpleBaseline, checkpoint_card
from training.transforms import IMAGENET_MEAN, IMAGENET_STD, AugmentConfig, CropConfig


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p, "train.yaml")
    p.add_argument("--resume", action="store_true", help="continue from last.pt in the run folder")
    return p


# ---------------------------------------------------------------- distributed setup
def init_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); starts a process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available()
    device = torch.device(f"cuda:{local}" if cuda else "cpu")
    if world > 1:
        if cuda:
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if cuda else "gloo")
        return dist.get_rank(), world, device
    return 0, 1, device


def resolve(path: str | Path) -> Path:
    path = Path(path)
    return path if path.is_absolute() else REPO_ROOT / path


# ---------------------------------------------------------------- building blocks
def build_datasets(cfg: dict, model_cfg: ModelConfig, codec: HeatmapCodec):
    """Train set from data.root plus data.extra_roots (datasets rendered separately, e.g. with
    other object pools), validation from data.val_root when set (a validation set rendered on
    its own), else from data.root."""
    d = cfg["data"]
    roots = [resolve(d["root"])] + [resolve(r) for r in d.get("extra_roots") or []]
    crop = CropConfig(model_cfg.input_width, model_cfg.input_height, float(cfg["crop"]["padding"]))
    aug = AugmentConfig(**cfg["augment"])

    def make(root, split, augment):
        return TopDownDataset(root / "annotations" / f"{split}.json", root / "images" / split, d["cls"], crop, codec,
                              augment=augment, seed=int(cfg["seed"]), turns=d.get("turns") or "none",
                              **sample_rule(d, bool(augment)))

    parts = [make(r, d["train_split"], aug) for r in roots]
    train_set = parts[0] if len(parts) == 1 else EpochConcat(parts)
    val_root = resolve(d["val_root"]) if d.get("val_root") else roots[0]
    return train_set, make(val_root, d["val_split"], None)


def sample_rule(data_cfg: dict, train: bool) -> dict:
    """The loader's keep rule (scenegen.coco.useful): data.min_keypoints and data.min_box_px for
    training; validation keeps every annotation with a box."""
    if not train:
        return {"min_keypoints": 0, "min_box_px": 2.0}
    return {"min_keypoints": int(data_cfg.get("min_keypoints", 1)), "min_box_px": float(data_cfg.get("min_box_px", 2.0))}


def lr_lambda(cfg: dict, total_steps: int):
    """Per-step learning-rate factor: linear warm-up, then cosine to min_factor or step decay."""
    s = cfg["schedule"]
    warm, kind = int(s["warmup_steps"]), s["type"]
    milestones = [int(m * total_steps) if m < 1 else int(m) for m in s.get("milestones", [])]

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        if kind == "cosine":
            t = min(1.0, (step - warm) / max(1, total_steps - warm))
            return s["min_factor"] + (1 - s["min_factor"]) * 0.5 * (1 + math.cos(math.pi * t))
        if kind == "step":
            return s["gamma"] ** sum(step >= m for m in milestones)
        raise ValueError(f"schedule.type: {kind!r} is not cosine or step")

    return f


def qat_settings(cfg: dict) -> dict:
    """`qat` section (training.qat): enabled, the step after which the activation ranges freeze,
    and distill_weight (0: none), the weight of distillation_loss to the float model the run
    starts from (model.init_from), which holds the INT8 copy to the float model's function
    instead of letting it drift on the training set."""
    q = cfg.get("qat") or {}
    out = {"enabled": bool(q.get("enabled", False)), "freeze_observers_step": int(q.get("freeze_observers_step") or 0)}
    try:
        out["distill_weight"] = float(q.get("distill_weight") or 0.0)
    except (TypeError, ValueError):
        raise SystemExit(f"training config: field 'qat.distill_weight': {q.get('distill_weight')!r} is not a number")
    if out["distill_weight"] < 0:
        raise SystemExit(f"training config: field 'qat.distill_weight': {out['distill_weight']} is negative")
    return out


def model_state(model: nn.Module, cfg: dict) -> dict:
    """The checkpoint's state_dict: SimpleBaseline's layout, also for a quantization-aware model."""
    return qat.float_state_dict(model) if qat_settings(cfg)["enabled"] else model.state_dict()


def checkpoint(model, optimizer, scheduler, step, epoch, cfg, model_cfg, codec, metrics, dataset_info) -> dict:
    schema = class_schema(cfg["data"]["cls"])
    return {
        "model_config": model_cfg.to_dict(),
        "state_dict": model_state(model, cfg),
        "qat": qat_settings(cfg),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": step,
        "epoch": epoch,
        "config": cfg,
        "class": schema.name,
        "keypoint_names": list(schema.keypoints),
        "schema_version": SCHEMA_VERSION,
        "codec": {"stride": codec.stride, "sigma": codec.sigma, "blur_kernel": int(cfg["codec"]["blur_kernel"])},
        "preprocess": {"color_order": "RGB", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                       "padding": float(cfg["crop"]["padding"])},
        "metrics": metrics,
        "data": dataset_info,
    }


def save_checkpoint(state: dict, path: Path) -> None:
    """torch.save to a temporary file, then rename: a reader never sees half a checkpoint."""
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


class JsonlLog:
    def __init__(self, path: Path, enabled: bool, resume_step: int | None = None):
        self.path, self.enabled = path, enabled
        if enabled and resume_step is not None and path.is_file():
            self.truncate_after(resume_step)

    def truncate_after(self, step: int) -> None:
        """Drop the records of steps after `step`: a run resumed from its checkpoint at `step`
        logs them again, and a log must say each step once. Written atomically."""
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # the torn last line of a killed run
            if not isinstance(record.get("step"), int) or record["step"] <= step:
                kept.append(line)
        atomic_write_text(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, **record) -> None:
        if self.enabled:
            with open(self.path, "a") as f:
                f.write(json.dumps(record) + "\n")


# ---------------------------------------------------------------- loops
def train_one_epoch(model, loader, optimizer, scheduler, device, epoch, step, stop_step, cfg, log, save_fn,
                    bar, teacher: nn.Module | None = None) -> tuple[int, float]:
    """One pass over the loader (from where the sampler starts). Returns (step, mean loss).
    `bar` is the run's tqdm bar (steps, with the ETA of the whole run); teacher: a frozen float
    model whose heatmaps the run also fits (qat.distill_weight)."""
    model.train()
    every_log, every_ckpt = int(cfg["output"]["log_every"]), int(cfg["output"]["checkpoint_every"])
    clip = float(cfg["optim"]["grad_clip"])
    q = qat_settings(cfg)
    freeze_at = q["freeze_observers_step"] if q["enabled"] else 0
    best_labelling = symmetry_mode(cfg) == "best"
    losses = []
    t0 = time.perf_counter()
    for batch in loader:
        if step >= stop_step:
            break
        x = batch["image"].to(device, non_blocking=True)
        target = batch["heatmaps"].to(device, non_blocking=True)
        weights = batch["weights"].to(device, non_blocking=True)
        pred = model(x)
        loss = heatmap_loss(pred, target, weights, batch["label_perms"] if best_labelling else None)
        if teacher is not None:
            with torch.no_grad():
                soft = teacher(x)
            loss = loss + q["distill_weight"] * distillation_loss(pred, soft)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), clip)
        optimizer.step()
        scheduler.step()
        step += 1
        if freeze_at and step == freeze_at:
            qat.set_observers(model, False)
        losses.append(loss.item())
        bar.update(1)
        bar.set_postfix(epoch=epoch, loss=f"{losses[-1]:.2e}", lr=f"{scheduler.get_last_lr()[0]:.1e}")
        if step % every_log == 0 or step == stop_step:
            dt = time.perf_counter() - t0
            log.write(kind="train", step=step, epoch=epoch, loss=float(np.mean(losses[-every_log:])),
                      lr=scheduler.get_last_lr()[0], crops_per_s=len(losses) * x.shape[0] / max(dt, 1e-9))
        if every_ckpt and step % every_ckpt == 0:
            save_fn(step, epoch)
    return step, float(np.mean(losses)) if losses else float("nan")


def distillation_teacher(cfg: dict, model_cfg: ModelConfig, device) -> nn.Module:
    """The float model of model.init_from (a checkpoint), frozen in eval mode: the teacher of
    a distilled quantization-aware run."""
    path = cfg["model"].get("init_from")
    if not path or str(path).endswith(".onnx") or not resolve(path).is_file():
        raise SystemExit(f"training config: field 'qat.distill_weight': distillation needs model.init_from to be a "
                         f"checkpoint (.pt) of the float model, got {path!r}")
    teacher = SimpleBaseline(model_cfg)
    teacher.load_state_dict(torch.load(resolve(path), map_location="cpu", weights_only=False)["state_dict"])
    teacher.to(device).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


def first_images(loader, batches: int = 8):
    """The input tensors of the loader's first `batches` batches (BatchNorm re-scaling data)."""
    return (b["image"] for _, b in zip(range(batches), loader))


def warm_start_from_onnx(model, path: Path, loader, model_cfg: ModelConfig, rank: int,
                         calibration_batches: int = 8) -> None:
    """model.init_from an exported FP32 model (the zoo's): its weights, with the BatchNorms
    the exporter folded given back a scale from the first training batches
    (training.onnx_import)."""
    arch, ours = onnx_import.architecture(path), model_cfg.to_dict()
    wrong = [f"model.{k}: {ours[k]} (the file has {arch[k]})" for k in ARCHITECTURE_FIELDS if ours[k] != arch[k]]
    if wrong:
        raise SystemExit(f"model.init_from: {path} was built differently: " + "; ".join(wrong))
    batches = first_images(loader, calibration_batches)
    line = onnx_import.warm_start(model, path, (model_cfg.input_height, model_cfg.input_width), batches)
    if rank == 0:
        print(line)


def expand_class(cfg: dict) -> dict:
    """`{cls}` in data.root and name becomes data.cls, so one config serves every class
    (`make train CLASS=table`)."""
    cls = cfg["data"]["cls"]
    cfg["data"]["root"] = str(cfg["data"]["root"]).replace("{cls}", cls)
    cfg["data"]["extra_roots"] = [str(r).replace("{cls}", cls) for r in cfg["data"].get("extra_roots") or []]
    if cfg["data"].get("val_root"):
        cfg["data"]["val_root"] = str(cfg["data"]["val_root"]).replace("{cls}", cls)
    if cfg["model"].get("init_from"):
        cfg["model"]["init_from"] = str(cfg["model"]["init_from"]).replace("{cls}", cls)
    cfg["name"] = str(cfg["name"]).replace("{cls}", cls)
    return cfg


def main(args) -> dict:
    cfg = expand_class(load_config(args.config, args.overrides))
    symmetry_mode(cfg)  # a bad loss.symmetry stops the run before any work
    rank, world, device = init_distributed()
    # Heatmaps and the head's small initial weights make denormal floats, which are many
    # times slower on CPUs (measured: 30 tiny steps 32 s -> 11 s). Flush them to zero.
    torch.set_flush_denormal(True)
    if world > 1 and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    torch.manual_seed(int(cfg["seed"]))
    out_dir = resolve(cfg["output"]["dir"]) / cfg["name"]
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out_dir)
    schema = class_schema(cfg["data"]["cls"])
    m = cfg["model"]
    model_cfg = ModelConfig(num_keypoints=schema.num_keypoints, backbone=m["backbone"], head=m["head"],
                            head_channels=list(m["head_channels"]), input_width=int(m["input_width"]),
                            input_height=int(m["input_height"]))
    codec = HeatmapCodec(model_cfg.input_width, model_cfg.input_height, model_cfg.stride,
                         float(cfg["codec"]["sigma"]), int(cfg["codec"]["blur_kernel"]))
    train_set, val_set = build_datasets(cfg, model_cfg, codec)
    o = cfg["optim"]
    per_rank_batch = int(o["batch_size"]) // world
    loader = make_loader(train_set, per_rank_batch, int(cfg["data"]["workers"]), shuffle=True,
                         seed=int(cfg["seed"]), distributed=world > 1)
    steps_per_epoch = len(loader)
    # schedule.steps fixes the run's length in steps (a time budget); else it is whole epochs.
    total_steps = int(cfg["schedule"].get("steps") or 0) or steps_per_epoch * int(cfg["schedule"]["epochs"])
    stop_step = min(total_steps, int(cfg["schedule"]["max_steps"]) or total_steps)

    model = SimpleBaseline(model_cfg)
    if m.get("backbone_weights"):
        n = model.load_backbone_weights(resolve(m["backbone_weights"]))
        if rank == 0:
            print(f"loaded {n} backbone tensors from {m['backbone_weights']}")
    if m.get("init_from") and not (args.resume and (out_dir / "last.pt").is_file()):
        # Warm start: all weights from an earlier run of this class (any input size: the
        # network is fully convolutional); optimizer and schedule start afresh.
        if not resolve(m["init_from"]).is_file():
            raise SystemExit(f"{args.config}: model.init_from: {resolve(m['init_from'])} not found (train that run "
                             f"first, e.g. `make train CLASS={cfg['data']['cls']}`, or set the path)")
        if str(m["init_from"]).endswith(".onnx"):
            warm_start_from_onnx(model, resolve(m["init_from"]), loader, model_cfg, rank)
        else:
            init = torch.load(resolve(m["init_from"]), map_location="cpu", weights_only=False)
            model.load_state_dict(init["state_dict"])
            if init.get("folded_batchnorms"):
                # A checkpoint rebuilt from an ONNX file (onnx_import.rescue_checkpoint): its
                # folded BatchNorms get their scale back, as for an .onnx init_from.
                onnx_import.calibrate_folded_batchnorms(model, init["folded_batchnorms"], first_images(loader))
            if rank == 0:
                print(f"initialised from {m['init_from']} (step {init.get('step')})")
    last, best = out_dir / "last.pt", out_dir / "best.pt"
    ckpt = torch.load(last, map_location="cpu", weights_only=False) if args.resume and last.is_file() else None
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
    q = qat_settings(cfg)
    if q["enabled"]:
        # After the float weights are in: BatchNorms fold into them, then INT8 rounding is simulated.
        done = qat.prepare(model)
        if ckpt is not None:
            # The activation ranges estimated so far (and whether they were frozen) resume too.
            model.load_state_dict(ckpt.get("qat_state") or {}, strict=False)
        if rank == 0:
            print(f"quantization-aware: {done['batchnorms_folded']} BatchNorms folded, "
                  f"{done['convolutions']} convolutions with INT8 weights and inputs")
    model.to(device)
    teacher = distillation_teacher(cfg, model_cfg, device) if q["enabled"] and q["distill_weight"] > 0 else None
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=float(o["lr"]),
                                  weight_decay=float(o["weight_decay"]))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg, total_steps))
    step, best_ap, metrics = 0, -1.0, {}
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        step, metrics = int(ckpt["step"]), ckpt.get("metrics", {})
        best_ap = float(ckpt.get("best_ap", -1.0))
        if rank == 0:
            print(f"resumed from {last} at step {step}")
    elif args.resume and rank == 0:
        print(f"no {last} yet; starting a new run")
    net = nn.parallel.DistributedDataParallel(model) if world > 1 else model
    log = JsonlLog(out_dir / "log.jsonl", rank == 0, step if ckpt is not None else None)
    dataset_info = {"root": str(cfg["data"]["root"]), "extra_roots": cfg["data"]["extra_roots"], "train_annotations": len(train_set),
                    "train_images": getattr(train_set, "num_images", None) or len(train_set.coco.imgs), "val_annotations": len(val_set)}

    def save(at_step: int, epoch: int, path: Path = last) -> None:
        if rank == 0:
            state = checkpoint(model, optimizer, scheduler, at_step, epoch, cfg, model_cfg, codec, metrics, dataset_info)
            state["best_ap"] = best_ap
            if q["enabled"]:
                state["qat_state"] = qat.quantizer_state(model)
            save_checkpoint(state, path)

    if rank == 0:
        print(f"{schema.name}: {len(train_set)} train / {len(val_set)} val crops, {world} process(es), "
              f"{steps_per_epoch} steps/epoch, steps {step} -> {stop_step}, run folder {out_dir}")
    eval_every = int(cfg["eval"]["every_epochs"])
    bar = tqdm(total=stop_step, initial=step, desc="train", unit="step", disable=rank != 0, dynamic_ncols=True)
    while step < stop_step:
        epoch, done = divmod(step, steps_per_epoch)
        loader.sampler.set_epoch(epoch, skip=done * per_rank_batch)
        step, mean_loss = train_one_epoch(net, loader, optimizer, scheduler, device, epoch, step, stop_step,
                                          cfg, log, save, bar, teacher)
        epoch_done = step % steps_per_epoch == 0
        if rank == 0 and ((epoch_done and (epoch + 1) % eval_every == 0) or step >= stop_step):
            card = checkpoint_card(checkpoint(model, optimizer, scheduler, step, epoch, cfg, model_cfg, codec, {}, {}))
            if q["enabled"]:
                qat.set_observers(model, False)  # judge the simulated INT8 model; no ranges from val
            metrics, _, _ = evaluate(torch_predictor(model, card), val_set, progress=False,
                                     symmetry=symmetry_mode(cfg))
            if q["enabled"] and not (q["freeze_observers_step"] and step >= q["freeze_observers_step"]):
                qat.set_observers(model, True)
            log.write(kind="val", step=step, epoch=epoch, train_loss=mean_loss, **metrics)
            bar.write(f"epoch {epoch} step {step}: loss {mean_loss:.3e}  val OKS AP {metrics['AP']:.4f} "
                  f"PCK@0.05 {metrics['PCK@0.05']:.4f}  mean px error {metrics['mean_px_error']}")
            if metrics["AP"] > best_ap:
                best_ap = metrics["AP"]
                save(step, epoch, best)
        save(step, epoch + int(epoch_done))
    bar.close()
    if world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return metrics


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
