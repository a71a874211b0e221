"""Warm-start PyTorch models from exported ONNX files (the zoo's FP32 models).

The zoo ships ONNX, not PyTorch checkpoints, so a user who wants to fine-tune a zoo model on
their own data (or a session whose run folders are gone) starts from the .onnx file:

    python -m training.train --set model.init_from=assets/zoo/keypoints_chair_fp32.onnx ...

Written here because no maintained library loads ONNX weights back into a *given* PyTorch
module: onnx2torch builds a new module graph of its own, which the trainer, the QAT pass and
the exporter do not know. The mapping is by execution order:

- The exporter (torch.onnx, TorchScript) writes Conv / ConvTranspose nodes in the order the
  modules ran, and in eval mode folds a BatchNorm that follows a Conv into that Conv's weight
  and bias (it leaves those after a ConvTranspose as BatchNormalization nodes).
- So the module's convolutions, recorded in the order a forward pass calls them, pair one to
  one with the graph's convolution nodes (shapes are checked), and a module BatchNorm either
  has its own node (loaded as is) or was folded (the Conv gets the folded weight and the
  BatchNorm becomes an identity plus the folded bias).

A folded BatchNorm loses its scale: in training mode it would normalise by batch statistics
and multiply by 1, a different function. `calibrate_folded_batchnorms` restores it from data:
with the channel mean m and variance v of the BatchNorm's input, weight sqrt(v + eps),
bias m + b, running stats (m, v) give exactly the folded function in eval mode and about it on
batches in training mode.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

CONVS = (nn.Conv2d, nn.ConvTranspose2d)
ONNX_OP = {nn.Conv2d: "Conv", nn.ConvTranspose2d: "ConvTranspose"}


def _execution_order(model: nn.Module, example: torch.Tensor) -> list[tuple[str, nn.Module, str | None]]:
    """(name, module, name of the conv or BatchNorm whose output it takes, or None) of every
    conv and BatchNorm, in call order."""
    names = {m: n for n, m in model.named_modules()}
    calls, outputs = [], {}
    hooks = []

    def hook(mod, inputs, output):
        # The outputs are kept (one example's worth) so that no id is reused during the pass.
        producer = outputs.get(id(inputs[0]))
        calls.append((names[mod], mod, producer[0] if producer and producer[1] is inputs[0] else None))
        outputs[id(output)] = (names[mod], output)

    for m in model.modules():
        if isinstance(m, CONVS + (nn.BatchNorm2d,)):
            hooks.append(m.register_forward_hook(hook))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(example)
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    return calls


def _onnx_layers(path: Path) -> tuple[list, dict]:
    """(the Conv, ConvTranspose and BatchNormalization nodes in graph order, {tensor name: array}
    of the weights)."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load(str(path)).graph
    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    for node in graph.node:
        # Weights can also come from Constant nodes, and the exporter writes equal tensors once
        # and passes the copies through Identity nodes.
        if node.op_type == "Constant" and node.attribute and node.attribute[0].HasField("t"):
            init[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
        elif node.op_type == "Identity" and node.input[0] in init:
            init[node.output[0]] = init[node.input[0]]
    layers = [n for n in graph.node if n.op_type in ("Conv", "ConvTranspose", "BatchNormalization")]
    return layers, init


def _bias(node, init: dict) -> np.ndarray | None:
    """A Conv / ConvTranspose node's bias, None when it has none."""
    return init[node.input[2]] if len(node.input) > 2 and node.input[2] else None


def load_onnx_weights(model: nn.Module, path: str | Path, example: torch.Tensor) -> dict:
    """Copy the weights of the ONNX file at `path` into `model` (same architecture, any input
    size). `example` is one input batch to trace the call order. Returns {"loaded": n convs,
    "folded": [names of BatchNorms that were folded into their conv]}; pass "folded" to
    `calibrate_folded_batchnorms` before training. Raises ValueError naming the file and the
    node when the architectures differ."""
    path = Path(path)
    layers, init = _onnx_layers(path)
    calls = _execution_order(model, example)
    convs = [(n, m) for n, m, _ in calls if isinstance(m, CONVS)]
    nodes = [n for n in layers if n.op_type != "BatchNormalization"]
    bn_nodes = {n.input[0]: n for n in layers if n.op_type == "BatchNormalization"}
    if len(convs) != len(nodes):
        raise ValueError(f"{path}: {len(nodes)} convolution nodes, the model has {len(convs)} convolutions; "
                         f"the architecture differs (model.backbone / model.head / model.head_channels)")
    conv_node = {}
    for (name, mod), node in zip(convs, nodes):
        if node.op_type != ONNX_OP[type(mod)] or node.input[1] not in init:
            raise ValueError(f"{path}: node {node.name or node.output[0]} is a {node.op_type}, module {name} "
                             f"a {type(mod).__name__}; the architecture differs")
        w = init[node.input[1]]
        if tuple(w.shape) != tuple(mod.weight.shape):
            raise ValueError(f"{path}: node {node.name or node.output[0]} has weight shape {tuple(w.shape)}, "
                             f"module {name} {tuple(mod.weight.shape)}; the architecture differs "
                             f"(model.backbone / model.head / model.head_channels / keypoint count)")
        conv_node[name] = node
    modules = dict(model.named_modules())
    folded = []
    with torch.no_grad():
        for name, mod in convs:
            node = conv_node[name]
            mod.weight.copy_(torch.from_numpy(init[node.input[1]].copy()))
            bias = _bias(node, init)
            if mod.bias is not None:
                mod.bias.copy_(torch.from_numpy(bias.copy()) if bias is not None else torch.zeros_like(mod.bias))
        for name, mod, producer in calls:
            if not isinstance(mod, nn.BatchNorm2d):
                continue
            if producer not in conv_node:
                raise ValueError(f"{path}: module {name} is a BatchNorm that does not follow a convolution; "
                                 "not supported")
            node = conv_node[producer]
            bn = bn_nodes.get(node.output[0])
            if bn is not None:  # kept as its own node: scale, bias, mean, var
                for attr, key in zip(("weight", "bias", "running_mean", "running_var"), bn.input[1:5]):
                    getattr(mod, attr).copy_(torch.from_numpy(init[key].copy()))
                eps = next((a.f for a in bn.attribute if a.name == "epsilon"), None)
                if eps is not None:
                    mod.eps = float(eps)
                continue
            conv = modules[producer]
            if conv.bias is not None:
                raise ValueError(f"{path}: convolution {producer} has a bias and a BatchNorm; not supported")
            bias = _bias(node, init)
            if bias is None:
                bias = np.zeros(mod.num_features, np.float32)
            # Identity plus the folded bias, exactly, in eval mode (var + eps = 1).
            mod.weight.fill_(1.0)
            mod.bias.copy_(torch.from_numpy(bias.copy()))
            mod.running_mean.zero_()
            mod.running_var.fill_(1.0 - mod.eps)
            folded.append(name)
    return {"loaded": len(convs), "folded": folded}


def calibrate_folded_batchnorms(model: nn.Module, folded: list[str], batches) -> int:
    """Give the folded BatchNorms back a scale: channel statistics of their inputs over
    `batches` (iterable of input tensors, eval mode). Keeps the eval-mode function exact.
    Returns the number of inputs seen."""
    modules = dict(model.named_modules())
    sums: dict[str, list] = {n: [0.0, 0.0, 0] for n in folded}
    hooks = []

    def make_hook(name):
        def hook(mod, inputs, output):
            x = inputs[0].detach().double().transpose(0, 1).reshape(mod.num_features, -1)
            s = sums[name]
            s[0] = s[0] + x.sum(1)
            s[1] = s[1] + (x * x).sum(1)
            s[2] += x.shape[1]
        return hook

    for n in folded:
        hooks.append(modules[n].register_forward_hook(make_hook(n)))
    was_training = model.training
    model.eval()
    seen = 0
    try:
        with torch.no_grad():
            for x in batches:
                model(x)
                seen += len(x)
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    if not seen:
        raise ValueError("calibrate_folded_batchnorms: no batches")
    with torch.no_grad():
        for n in folded:
            bn = modules[n]
            total, total_sq, count = sums[n]
            mean = total / count
            var = (total_sq / count - mean * mean).clamp_min(0.0)
            bias = bn.bias.double()  # the folded bias: the BatchNorm is identity + bias now
            bn.running_mean.copy_(mean.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_((bias + mean).float())
    return seen


def warm_start(model: nn.Module, path: str | Path, input_hw: tuple[int, int], batches) -> str:
    """load_onnx_weights, then calibrate_folded_batchnorms on `batches` (input tensors, e.g. the
    first training batches): what the trainers do for `model.init_from: FILE.onnx`. Returns a
    line for the log."""
    done = load_onnx_weights(model, path, torch.zeros(1, 3, *input_hw))
    seen = calibrate_folded_batchnorms(model, done["folded"], batches)
    return (f"initialised from {path}: {done['loaded']} convolutions, {len(done['folded'])} folded "
            f"BatchNorms re-scaled on {seen} training inputs")


def architecture(path: str | Path) -> dict:
    """The SimpleBaseline settings (training.model.ARCHITECTURE_FIELDS) an exported keypoint
    model was built with, read from its graph; the cards say it too (`architecture`), older
    cards do not."""
    layers, init = _onnx_layers(Path(path))
    convs = [n for n in layers if n.op_type != "BatchNormalization"]
    up = [n for n in convs if n.op_type == "ConvTranspose"]
    head_nodes = up if up else convs[-4:-1]

    def shape(n):
        return init[n.input[1]].shape

    # ConvTranspose weights are (in, out, k, k), Conv weights (out, in, k, k).
    head_channels = [int(shape(n)[1] if n.op_type == "ConvTranspose" else shape(n)[0]) for n in head_nodes]
    width = int(shape(convs[-1 - len(head_nodes) - 1])[0])  # the backbone's last convolution
    backbone = {576: "mobilenet_v3_small", 960: "mobilenet_v3_large"}.get(width, f"unknown ({width} channels)")
    return {"backbone": backbone, "head": "deconv" if up else "upsample", "head_channels": head_channels,
            "num_keypoints": int(shape(convs[-1])[0])}


def rescue_checkpoint(onnx_path: str | Path, card_path: str | Path, config_path: str | Path) -> dict:
    """A checkpoint in training.train's layout, rebuilt from an exported FP32 keypoint model and
    its card: what a run needs to start from a zoo that ships ONNX files only (a zoo exported
    before the export published checkpoints; training.orientation --init-from MODEL.onnx).

    The weights are exact in eval mode (load_onnx_weights). The BatchNorms the exporter folded
    are listed in `folded_batchnorms`; training.train re-scales them on its first batches when a
    run starts from this file (as for an .onnx init_from). The run config is `config_path`'s
    with what the card says of the lost run (class, data roots, model, initialisation, steps)
    written over it; `rescued_from` says where it all came from."""
    from edgemap.fileio import sha256_file
    from edgemap.model_card import read_card
    from edgemap.config import load_config
    from edgemap.schema import SCHEMA_VERSION
    from training.model import ModelConfig, SimpleBaseline

    onnx_path, card_path = Path(onnx_path), Path(card_path)
    card = read_card(card_path)
    missing = [k for k in ("class", "keypoint_names", "source_checkpoint", "training_data", "output", "crop", "metrics")
               if k not in card]
    if missing:
        raise ValueError(f"{card_path}: field {missing[0]!r} missing; not a keypoint model card")
    src, data = card["source_checkpoint"], card["training_data"]
    model_cfg = ModelConfig(**src["model_config"])
    model = SimpleBaseline(model_cfg)
    done = load_onnx_weights(model, onnx_path, torch.zeros(1, 3, model_cfg.input_height, model_cfg.input_width))
    cfg = load_config(config_path)
    cfg["data"].update({"cls": card["class"], "root": data["root"], "extra_roots": list(data.get("extra_roots") or [])})
    val_split = Path(card["metrics"].get("split") or "")
    if val_split.parent.name == "annotations":  # <root>/annotations/<split>.json
        cfg["data"]["val_root"] = str(val_split.parent.parent)
    cfg["model"].update({**model_cfg.to_dict(), "init_from": data.get("initialised_from")})
    cfg["schedule"]["steps"] = src.get("step")
    cfg["crop"]["padding"] = float(card["crop"]["padding"])
    out = card["output"]
    return {
        "model_config": model_cfg.to_dict(),
        "state_dict": model.state_dict(),
        "folded_batchnorms": done["folded"],
        "qat": {"enabled": False, "freeze_observers_step": 0, "distill_weight": 0.0},
        "step": src.get("step"),
        "epoch": src.get("epoch"),
        "config": cfg,
        "class": card["class"],
        "keypoint_names": list(card["keypoint_names"]),
        "schema_version": SCHEMA_VERSION,
        "codec": {"stride": out["stride"], "sigma": out["sigma"], "blur_kernel": out["blur_kernel"]},
        "preprocess": {"color_order": card["color_order"], "mean": card["mean"], "std": card["std"],
                       "padding": float(card["crop"]["padding"])},
        "metrics": src.get("training_metrics") or {},
        "data": {"train_images": data.get("image_count"), "train_annotations": data.get("annotation_count"),
                 "root": data["root"], "extra_roots": list(data.get("extra_roots") or []),
                 "seed_range": data.get("seed_range")},
        "rescued_from": {"onnx": str(onnx_path), "onnx_sha256": sha256_file(onnx_path), "card": str(card_path),
                         "lost_checkpoint": src.get("path"), "lost_checkpoint_sha256": src.get("sha256")},
    }
