"""SimpleBaseline (Xiao et al. 2018) on torchvision MobileNetV3 features.

Backbone features at stride 32, three upsampling stages to stride 4, a 1x1 convolution to K
heatmaps. The model is described by a `ModelConfig` that travels inside every checkpoint, so
evaluation and export rebuild it from the file alone.

The head is kept to operators TensorRT and ONNX Runtime quantize well: ConvTranspose2d (4x4,
stride 2, padding 1) + BatchNorm + ReLU, or, with head="upsample", nearest 2x upsampling + 3x3
convolution + BatchNorm + ReLU (no ConvTranspose for toolchains that handle it poorly).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn
from torchvision.models import mobilenet_v3_large, mobilenet_v3_small

BACKBONES = {"mobilenet_v3_small": mobilenet_v3_small, "mobilenet_v3_large": mobilenet_v3_large}
HEADS = ("deconv", "upsample")
# The settings that fix the network's weights (input size aside): in every card as `architecture`.
ARCHITECTURE_FIELDS = ("backbone", "head", "head_channels", "num_keypoints")
BACKBONE_STRIDE = 32


@dataclass
class ModelConfig:
    num_keypoints: int
    backbone: str = "mobilenet_v3_small"
    head: str = "deconv"
    head_channels: list[int] = field(default_factory=lambda: [128, 128, 128])
    input_width: int = 192
    input_height: int = 256

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"model.backbone: {self.backbone!r} is not one of {sorted(BACKBONES)}")
        if self.head not in HEADS:
            raise ValueError(f"model.head: {self.head!r} is not one of {HEADS}")
        if len(self.head_channels) != 3:
            raise ValueError(f"model.head_channels: need 3 stages (stride 32 -> 4), got {self.head_channels}")
        for name in ("input_width", "input_height"):
            if getattr(self, name) % BACKBONE_STRIDE:
                raise ValueError(f"model.{name}: {getattr(self, name)} must be a multiple of {BACKBONE_STRIDE}")
        self.head_channels = [int(c) for c in self.head_channels]

    @property
    def stride(self) -> int:
        return BACKBONE_STRIDE // 2 ** len(self.head_channels)

    def to_dict(self) -> dict:
        return asdict(self)


def _up_stage(cin: int, cout: int, head: str) -> nn.Sequential:
    if head == "deconv":
        up = [nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1, bias=False)]
    else:
        up = [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(cin, cout, 3, padding=1, bias=False)]
    return nn.Sequential(*up, nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SimpleBaseline(nn.Module):
    """Image (N, 3, H, W), normalised RGB -> heatmaps (N, K, H/4, W/4)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = BACKBONES[cfg.backbone]().features
        cin = self.backbone[-1].out_channels
        stages = []
        for cout in cfg.head_channels:
            stages.append(_up_stage(cin, cout, cfg.head))
            cin = cout
        self.head = nn.Sequential(*stages)
        self.final = nn.Conv2d(cin, cfg.num_keypoints, 1)
        self._init_head()

    def _init_head(self):
        # As in SimpleBaseline: small normal weights for the new layers, zero final bias.
        for m in self.head.modules():
            if isinstance(m, (nn.ConvTranspose2d, nn.Conv2d)):
                nn.init.normal_(m.weight, std=0.001)
        nn.init.normal_(self.final.weight, std=0.001)
        nn.init.zeros_(self.final.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.final(self.head(self.backbone(x)))

    def load_backbone_weights(self, path: str | Path) -> int:
        """Load local ImageNet weights (a torchvision MobileNetV3 state_dict, whole model or
        features only) into the backbone. Returns the number of tensors loaded."""
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        feats = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
        feats = feats or dict(state)
        missing, unexpected = self.backbone.load_state_dict(feats, strict=False)
        if unexpected or len(missing) == len(self.backbone.state_dict()):
            raise ValueError(f"{path}: not {self.cfg.backbone} weights "
                             f"({len(unexpected)} unexpected keys, {len(missing)} missing)")
        return len(feats)


def build_model(cfg: ModelConfig) -> SimpleBaseline:
    return SimpleBaseline(cfg)


def load_checkpoint_model(path: str | Path) -> tuple[SimpleBaseline, dict]:
    """Rebuild a model from a checkpoint alone. Returns (model in eval mode, checkpoint dict)."""
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    for key in ("model_config", "state_dict"):
        if key not in ckpt:
            raise ValueError(f"{path}: field '{key}' missing; not a training.train checkpoint")
    model = SimpleBaseline(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def checkpoint_card(ckpt: dict) -> dict:
    """The model-card fields (docs/formats/model_cards.md) that follow from a
    checkpoint: how to make the input and read the output. The exporter adds precision,
    training data and measured metrics."""
    mc = ckpt["model_config"]
    pre = ckpt["preprocess"]
    return {
        "class": ckpt["class"],
        "keypoint_names": list(ckpt["keypoint_names"]),
        "input_width": mc["input_width"],
        "input_height": mc["input_height"],
        "color_order": pre["color_order"],
        "mean": list(pre["mean"]),
        "std": list(pre["std"]),
        "pixel_scale": "pixel / 255 then (x - mean) / std",
        "crop": {"padding": pre["padding"], "aspect_ratio": mc["input_width"] / mc["input_height"],
                 **turn_fields(ckpt)},
        # What training.onnx_import needs to warm-start a run from the exported file.
        "architecture": {k: mc[k] for k in ARCHITECTURE_FIELDS},
        "output": {"type": "heatmaps", "stride": ckpt["codec"]["stride"], "sigma": ckpt["codec"]["sigma"],
                   "decode": "argmax + DARK", "blur_kernel": ckpt["codec"]["blur_kernel"],
                   **flip_fields(ckpt)},
    }


def turn_fields(ckpt: dict) -> dict:
    """`upright_turns: true` for a model trained on crops turned upright by quarter turns
    (data.turns: label): it expects its input turned so, by a turn model or the labels."""
    turns = ((ckpt.get("config") or {}).get("data") or {}).get("turns") or "none"
    return {"upright_turns": True} if turns == "label" else {}


def flip_fields(ckpt: dict) -> dict:
    """`flip_pairs` (keypoints a mirrored crop swaps) for a model trained on mirrored crops:
    only such a model may be run with the flip test, so the card says it only then."""
    flip_prob = ((ckpt.get("config") or {}).get("augment") or {}).get("flip_prob", 0.0)
    if not flip_prob:
        return {}
    from edgemap.schema import class_schema

    return {"flip_pairs": [list(p) for p in class_schema(ckpt["class"]).flip_pairs]}
