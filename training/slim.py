"""A trained keypoint model with a narrower head: the warm start for a faster model.

    python -m training.slim --checkpoint cache/runs/chair_f/best.pt --head-channels 64 64 64 \
        --out cache/runs/chair_slim64_init.pt
    python -m training.train --set data.cls=chair --set "model.head_channels=[64, 64, 64]" \
        --set model.init_from=cache/runs/chair_slim64_init.pt ...

Why: the head's three upsampling layers do most of the keypoint network's work (about 150 M of
180 M multiply-adds per 192x128 crop with 128 channels; docs/benchmarks.md), and a 64-channel
head halves the edge node's keypoint stage. Training that head from scratch throws away what the
trained one knows; keeping its most important channels (network slimming, Liu et al. 2017) and
fine-tuning starts close to it. The backbone and the kept channels' weights are copied exactly.

A channel's importance in stage i: its BatchNorm gain |gamma| / sqrt(var + eps) times the L1
norm of the weights that make it, times the L1 norm of the next layer's weights that read it.
--checkpoint takes a training.train checkpoint or an exported FP32 ONNX model (the zoo's; its
folded BatchNorms carry their scale in the weights, which the same product measures).

Written here: torch.nn.utils.prune zeroes weights in place but never makes a layer narrower.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch import nn

from edgemap.model_card import card_path, read_card_beside
from training.model import ModelConfig, SimpleBaseline, load_checkpoint_model
from training.train import save_checkpoint


def _up(stage: nn.Sequential) -> tuple[nn.Module, nn.BatchNorm2d]:
    """(upsampling conv, BatchNorm) of a head stage: deconv [ConvT, BN, ReLU] or upsample
    [Upsample, Conv, BN, ReLU]."""
    convs = [m for m in stage if isinstance(m, (nn.ConvTranspose2d, nn.Conv2d))]
    bns = [m for m in stage if isinstance(m, nn.BatchNorm2d)]
    return convs[0], bns[0]


def _out_axis(conv: nn.Module) -> int:
    return 1 if isinstance(conv, nn.ConvTranspose2d) else 0  # ConvTranspose weights are (in, out, k, k)


def _l1_per(weight: torch.Tensor, axis: int) -> torch.Tensor:
    dims = [d for d in range(weight.dim()) if d != axis]
    return weight.abs().sum(dims)


def channel_importance(model: SimpleBaseline) -> list[torch.Tensor]:
    """Per head stage, (C,) importance of each output channel (see the module docstring)."""
    stages = [_up(s) for s in model.head]
    out = []
    for i, (conv, bn) in enumerate(stages):
        gain = bn.weight.abs() / torch.sqrt(bn.running_var + bn.eps)
        made = _l1_per(conv.weight, _out_axis(conv))
        if i + 1 < len(stages):
            nxt = stages[i + 1][0]
            read = _l1_per(nxt.weight, 1 - _out_axis(nxt))
        else:
            read = _l1_per(model.final.weight, 1)
        out.append(gain * made * read)
    return out


def slim(model: SimpleBaseline, head_channels: list[int]) -> tuple[SimpleBaseline, list[list[int]]]:
    """A copy of `model` whose head stages keep the `head_channels` most important channels each
    (in their original order). Returns the new model (eval mode) and the kept indices per stage."""
    cfg = model.cfg
    if len(head_channels) != len(cfg.head_channels):
        raise ValueError(f"--head-channels: {len(cfg.head_channels)} stages needed, got {head_channels}")
    for i, (new, old) in enumerate(zip(head_channels, cfg.head_channels)):
        if not 0 < new <= old:
            raise ValueError(f"--head-channels: stage {i} has {old} channels; keep 1 to {old}, not {new}")
    kept = [sorted(torch.topk(imp, n).indices.tolist()) for imp, n in zip(channel_importance(model), head_channels)]
    small = SimpleBaseline(ModelConfig(**{**cfg.to_dict(), "head_channels": list(head_channels)}))
    small.backbone.load_state_dict(model.backbone.state_dict())
    with torch.no_grad():
        prev = None  # input channels kept (None: all, the backbone's)
        for (conv, bn), (sconv, sbn), keep in zip((_up(s) for s in model.head), (_up(s) for s in small.head), kept):
            w = conv.weight
            o = _out_axis(conv)
            w = w.index_select(o, torch.tensor(keep))
            if prev is not None:
                w = w.index_select(1 - o, torch.tensor(prev))
            sconv.weight.copy_(w)
            for name in ("weight", "bias", "running_mean", "running_var"):
                getattr(sbn, name).copy_(getattr(bn, name)[keep])
            sbn.num_batches_tracked.copy_(bn.num_batches_tracked)
            prev = keep
        small.final.weight.copy_(model.final.weight[:, prev])
        small.final.bias.copy_(model.final.bias)
    return small.eval(), kept


def load_any(path: Path) -> tuple[SimpleBaseline, dict]:
    """(model, checkpoint-like dict) from a training.train checkpoint or an exported FP32 .onnx."""
    if path.suffix == ".onnx":
        from training import onnx_import

        arch = onnx_import.architecture(path)
        card = read_card_beside(path) if card_path(path).is_file() else {}
        cfg = ModelConfig(**arch, input_width=int(card.get("input_width", 192)),
                          input_height=int(card.get("input_height", 256)))
        model = SimpleBaseline(cfg)
        onnx_import.load_onnx_weights(model, path, torch.zeros(1, 3, cfg.input_height, cfg.input_width))
        return model.eval(), {"model_config": cfg.to_dict(), "card": card}
    return load_checkpoint_model(path)


def describing_fields(src: dict) -> dict:
    """What makes the slimmed checkpoint self-describing like a trained one (class, keypoint
    names, preprocessing, heatmap codec, the run config), so that training.evaluate and the
    exporter read it: a checkpoint's own fields, or an ONNX model's card turned into them."""
    if "card" not in src:
        return {k: v for k, v in src.items() if k not in ("model_config", "state_dict", "optimizer", "scheduler",
                                                          "step", "epoch", "metrics", "scaler", "qat")}
    card = src["card"]
    if not card:
        return {}
    out = card.get("output", {})
    return {"class": card["class"], "keypoint_names": list(card["keypoint_names"]),
            "preprocess": {"color_order": card["color_order"], "mean": card["mean"], "std": card["std"],
                           "padding": card["crop"]["padding"]},
            "codec": {"stride": out["stride"], "sigma": out["sigma"], "blur_kernel": out["blur_kernel"]},
            # The card lists flip_pairs only for a model trained on mirrored crops.
            "config": {"augment": {"flip_prob": 0.5 if out.get("flip_pairs") else 0.0}}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.slim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="training.train checkpoint or exported FP32 .onnx")
    p.add_argument("--head-channels", type=int, nargs="+", required=True, metavar="C")
    p.add_argument("--out", type=Path, required=True, help="the slimmed checkpoint (.pt) for model.init_from")
    args = p.parse_args(argv)
    if not args.checkpoint.is_file():
        raise SystemExit(f"--checkpoint: {args.checkpoint} not found")
    model, src = load_any(args.checkpoint)
    try:
        small, kept = slim(model, args.head_channels)
    except ValueError as e:
        raise SystemExit(f"{args.checkpoint}: {e}")
    ckpt = {**describing_fields(src), "model_config": small.cfg.to_dict(), "state_dict": small.state_dict(),
            "step": 0, "slimmed_from": str(args.checkpoint), "kept_channels": kept}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(ckpt, args.out)
    print(f"{args.out}: head {model.cfg.head_channels} -> {small.cfg.head_channels}; train it with "
          f"--set \"model.head_channels={list(small.cfg.head_channels)}\" --set model.init_from={args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
