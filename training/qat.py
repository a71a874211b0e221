"""Quantization-aware fine-tuning of a keypoint model, so its INT8 export keeps the FP32 accuracy.

Post-training INT8 (export.quantize) of the MobileNetV3 keypoint models loses 3.5 to 8 OKS AP
points (docs/export.md), more than the zoo's 1.5-point gate. QAT fine-tunes the float weights
while the forward pass sees the same rounding as the deployed INT8 graph, so the weights settle
where that rounding costs little. The quantization simulated here is the one export.quantize
builds and TensorRT runs (explicit QDQ):

  weights      symmetric INT8, scale max|w| / 127 per output channel for Conv (axis 0) and per
               tensor for ConvTranspose (what TensorRT's deconvolution kernels accept)
  activations  symmetric INT8 (zero point 0), one scale per tensor, on the input of every
               convolution, from a moving average of the batch ranges (torch.ao FakeQuantize)
  BatchNorm    folded into the preceding convolution first (torch.nn.utils.fusion), as
               quant_pre_process and TensorRT fold it, then frozen: the weight the fine-tuning
               rounds is the weight that will be deployed

The model keeps SimpleBaseline's layout (a folded BatchNorm becomes an identity plus the folded
bias: weight 1, mean 0, variance 1 - eps), so `float_state_dict` is an ordinary checkpoint state
that training.model, export.zoo and export.quantize read as any other. Used by training.train
when `qat.enabled` is true (configs/train_qat.yaml).

Not torch.ao's FX prepare/convert flow: the INT8 graph is still made by export.quantize from
the fine-tuned float weights (the tested QDQ path with the zoo's gate), so only the simulation
is needed here, and it is built from library pieces (FakeQuantize, a weight parametrization,
fuse_conv_bn_weights) wired by hand onto the convolutions.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.ao.quantization import FakeQuantize, MovingAverageMinMaxObserver
from torch.nn.utils import parametrize
from torch.nn.utils.fusion import fuse_conv_bn_weights

QMAX = 127  # symmetric INT8: [-127, 127], zero point 0 (onnxruntime's symmetric range)
CONVS = (nn.Conv2d, nn.ConvTranspose2d)


class FoldedBatchNorm2d(nn.BatchNorm2d):
    """A BatchNorm whose statistics were folded into the convolution before it: always in
    eval mode (an identity plus bias), so training neither uses batch statistics nor moves it."""

    def train(self, mode: bool = True):
        return super().train(False)


def fold_batchnorms(model: nn.Module) -> int:
    """Fold every BatchNorm2d that directly follows a Conv2d / ConvTranspose2d in an
    nn.Sequential into that convolution's weight; the BatchNorm keeps only the folded bias.
    Returns the number folded. The model's output is unchanged (eval mode)."""
    folded = 0
    for seq in model.modules():
        if not isinstance(seq, nn.Sequential):
            continue
        kids = list(seq.children())
        for conv, bn in zip(kids, kids[1:]):
            if not (isinstance(conv, CONVS) and type(bn) is nn.BatchNorm2d):
                continue
            w, b = fuse_conv_bn_weights(conv.weight, conv.bias, bn.running_mean, bn.running_var, bn.eps, bn.weight,
                                        bn.bias, transpose=isinstance(conv, nn.ConvTranspose2d))
            with torch.no_grad():
                conv.weight.copy_(w)
                if conv.bias is not None:
                    conv.bias.zero_()
                bn.weight.fill_(1.0)
                bn.bias.copy_(b)
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)  # (x - 0) / sqrt(1 - eps + eps) = x
            bn.weight.requires_grad_(False)
            bn.__class__ = FoldedBatchNorm2d
            bn.eval()
            folded += 1
    return folded


class WeightFakeQuant(nn.Module):
    """Symmetric INT8 rounding of a weight with the scale taken from the weight itself (as
    onnxruntime computes it), per output channel (`axis`) or per tensor (axis None).
    Gradients pass straight through (torch's fake_quantize ops)."""

    def __init__(self, axis: int | None):
        super().__init__()
        self.axis = axis

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        if self.axis is None:
            scale = w.detach().abs().max().clamp_min(1e-12) / QMAX
            return torch.fake_quantize_per_tensor_affine(w, scale, 0, -QMAX, QMAX)
        dims = [d for d in range(w.dim()) if d != self.axis]
        scale = (w.detach().abs().amax(dim=dims).clamp_min(1e-12) / QMAX).float()
        zero = torch.zeros_like(scale, dtype=torch.int32)
        return torch.fake_quantize_per_channel_affine(w, scale, zero, self.axis, -QMAX, QMAX)


def activation_fake_quant() -> FakeQuantize:
    return FakeQuantize(observer=MovingAverageMinMaxObserver, quant_min=-QMAX, quant_max=QMAX, dtype=torch.qint8,
                        qscheme=torch.per_tensor_symmetric)


def _quantize_input(module: nn.Module, args: tuple):
    return (module.input_fq(args[0]),) + tuple(args[1:])


def prepare(model: nn.Module) -> dict:
    """Make `model` (a SimpleBaseline, float weights loaded) quantization-aware in place:
    fold its BatchNorms, round every convolution's weight and input as INT8 does. Returns
    counts of what was done."""
    folded = fold_batchnorms(model)
    convs = 0
    for m in model.modules():
        if not isinstance(m, CONVS):
            continue
        # ONNX ConvTranspose weights are (Cin, Cout/g, kh, kw): per tensor, as export.quantize does.
        parametrize.register_parametrization(m, "weight", WeightFakeQuant(None if isinstance(m, nn.ConvTranspose2d)
                                                                         else 0))
        m.input_fq = activation_fake_quant()
        m.register_forward_pre_hook(_quantize_input)
        convs += 1
    return {"batchnorms_folded": folded, "convolutions": convs}


def set_observers(model: nn.Module, enabled: bool) -> None:
    """Freeze (False) or resume (True) the activation range estimates; the rounding stays on."""
    for m in model.modules():
        if isinstance(m, FakeQuantize):
            if enabled:
                m.enable_observer()
            else:
                m.disable_observer()


def quantizer_state(model: nn.Module) -> dict:
    """The activation quantizers' state (ranges, scales, observer on/off), for resuming."""
    return {k: v for k, v in model.state_dict().items() if ".input_fq." in k}


def float_state_dict(model: nn.Module) -> dict:
    """The plain SimpleBaseline state of a prepared model: float (unrounded) weights, folded
    BatchNorms as identities with bias, no quantizer state. Loads into SimpleBaseline."""
    out = {}
    for key, value in model.state_dict().items():
        if ".input_fq." in key:
            continue
        out[key.replace("parametrizations.weight.original", "weight")] = value
    return out
