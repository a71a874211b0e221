"""A depth-sensor noise model for rendered depth, like an active stereo camera's (RealSense D455).

Rendered depth is perfect; a real sensor's is not. The model works in the disparity domain of
a stereo pair, which gives noise that grows with the square of the distance as real stereo
depth does, then removes measurements where real sensors lose them: at depth edges, on thin
parts (which lie entirely inside the edge band), on dark surfaces (absorbing the projector's
infrared pattern), outside the working range, and in random speckles.

No library offers a sensor model for synthetic depth, so this one is written here.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class DepthNoise:
    baseline_m: float = 0.095  # D455 stereo baseline
    disparity_sigma_px: float = 0.08  # sub-pixel matching noise
    disparity_step_px: float = 1.0 / 32  # sub-pixel quantisation of the matcher
    min_range_m: float = 0.4
    max_range_m: float = 8.0
    edge_jump_m: float = 0.05  # a jump between neighbours larger than this (relative to z) is an edge
    edge_band_px: int = 2
    edge_drop: float = 0.6
    dark_level: int = 25  # grey value under which the surface is "dark"
    dark_drop: float = 0.5
    speckle_drop: float = 0.002

    def apply(self, depth_m: np.ndarray, fx: float, rng: np.random.Generator,
              rgb: np.ndarray | None = None) -> np.ndarray:
        """(H, W) float metres (0 = none) -> noisy (H, W) float32 metres (0 = none)."""
        z = depth_m.astype(np.float64)
        valid = (z > self.min_range_m) & (z < self.max_range_m)
        fb = fx * self.baseline_m
        disp = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
        disp = disp + rng.normal(0.0, self.disparity_sigma_px, z.shape)
        disp = np.round(disp / self.disparity_step_px) * self.disparity_step_px
        valid &= disp > 0
        out = np.where(valid, fb / np.where(valid, disp, 1.0), 0.0)

        drop = self._edge_band(z) & (rng.random(z.shape) < self.edge_drop)
        if rgb is not None:
            grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
            drop |= (grey < self.dark_level) & (rng.random(z.shape) < self.dark_drop)
        drop |= rng.random(z.shape) < self.speckle_drop
        out[drop] = 0.0
        return out.astype(np.float32)

    def _edge_band(self, z: np.ndarray) -> np.ndarray:
        """Pixels within `edge_band_px` of a depth discontinuity (thin parts fall inside)."""
        zf = z.astype(np.float32)
        grow = cv2.dilate(zf, np.ones((3, 3), np.uint8))
        shrink = cv2.erode(zf, np.ones((3, 3), np.uint8))
        jump = (grow - shrink) > self.edge_jump_m * np.maximum(zf, 1.0)
        if self.edge_band_px > 1:
            k = 2 * self.edge_band_px - 1
            jump = cv2.dilate(jump.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        return jump
