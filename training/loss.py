"""The keypoint trainer's losses: heatmap MSE, its symmetry-aware form, distillation.

A symmetric object (a table: `yaw2` or `yaw4`, docs/formats/objects.md) has several labellings
that fit one image equally well. The dataset labels it by the camera-facing rule, which flips
the labels at 45 degrees of yaw where the image looks the same on both sides; the network then
has to learn where the flip falls. `symmetry: best` instead scores each sample against the
labelling of its symmetry group that its prediction fits best (the minimum of the loss over the
group), so any labelling of the group is right; the runtime's PnP tries every labelling anyway.
"""
from __future__ import annotations

import torch

SYMMETRY_MODES = ("rule", "best")


def heatmap_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
                 label_perms: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over heatmap cells, keypoints weighted by visibility (SimpleBaseline's
    JointsMSELoss, with its 0.5 factor).

    label_perms (N, G, K): each sample's equivalent labellings (ClassSchema.symmetry_permutations,
    the dataset's `label_perms`); given, each sample's loss is the minimum over its G labellings
    of the targets. Rows that are all the identity (chairs) give exactly the plain loss.
    """
    if label_perms is None:
        return 0.5 * (((pred - target) ** 2).mean(dim=(2, 3)) * weights).mean()
    n = pred.shape[0]
    rows = torch.arange(n, device=pred.device)[:, None, None]
    perms = label_perms.to(pred.device).long()
    targets = target[rows, perms]  # (N, G, K, h, w): label k of labelling g is target[perm[g, k]]
    w = weights[rows, perms]  # (N, G, K)
    per_labelling = (((pred[:, None] - targets) ** 2).mean(dim=(3, 4)) * w).mean(dim=2)  # (N, G)
    return 0.5 * per_labelling.min(dim=1).values.mean()


def distillation_loss(pred: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Mean squared error to a teacher network's heatmaps over every keypoint and cell (the
    teacher's guess for a hidden keypoint is signal too), with heatmap_loss's 0.5 factor."""
    return 0.5 * ((pred - teacher) ** 2).mean()


def symmetry_mode(cfg: dict) -> str:
    """`loss.symmetry` of a training config: rule (the dataset's labels as they are, the
    default) or best (the minimum over the object's symmetry group)."""
    mode = (cfg.get("loss") or {}).get("symmetry", "rule")
    if mode not in SYMMETRY_MODES:
        raise SystemExit(f"training config: field 'loss.symmetry': {mode!r} is not one of {SYMMETRY_MODES}")
    return mode
