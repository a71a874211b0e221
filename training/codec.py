"""The heatmap codec of training and evaluation; the runtime decodes with the same functions.

Coordinates and decoding are edgemap.topdown's (the edge node has them without torch): pixel
centres at integer coordinates in the input crop, heatmap cell (u, v) at stride s centred at
x = (u + 0.5) * s - 0.5, so a horizontal flip of the crop is exactly a flip of the heatmap.

encode(): an unnormalised Gaussian (peak 1) centred at the sub-pixel keypoint position.
decode(): edgemap.topdown.dark_decode (argmax, then DARK sub-pixel refinement), in crop pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemap.topdown import crop_to_heatmap, dark_decode, heatmap_to_crop


@dataclass(frozen=True)
class HeatmapCodec:
    input_width: int
    input_height: int
    stride: int = 4
    sigma: float = 2.0  # in heatmap cells
    blur_kernel: int = 0  # DARK's modulation blur (odd size) for noisy network outputs; 0 = off

    @property
    def heatmap_size(self) -> tuple[int, int]:
        """(width, height) of the heatmaps."""
        return self.input_width // self.stride, self.input_height // self.stride

    def to_heatmap(self, xy: np.ndarray) -> np.ndarray:
        return crop_to_heatmap(xy, self.stride)

    def to_input(self, uv: np.ndarray) -> np.ndarray:
        return heatmap_to_crop(uv, self.stride)

    def encode(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) keypoints [x, y, v] in input-crop pixels -> heatmaps (K, h, w) float32 and
        target weights (K,) float32: 1 where v > 0 and the Gaussian centre is on the heatmap."""
        w, h = self.heatmap_size
        k = len(keypoints)
        uv = self.to_heatmap(keypoints[:, :2])
        weights = ((keypoints[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5)
                   & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)).astype(np.float32)
        xs = np.arange(w, dtype=np.float32)
        ys = np.arange(h, dtype=np.float32)
        gx = np.exp(-((xs[None, :] - uv[:, :1]) ** 2) / (2 * self.sigma ** 2))  # (K, w)
        gy = np.exp(-((ys[None, :] - uv[:, 1:2]) ** 2) / (2 * self.sigma ** 2))  # (K, h)
        heatmaps = (gy[:, :, None] * gx[:, None, :]).astype(np.float32)
        heatmaps *= weights[:, None, None]
        assert heatmaps.shape == (k, h, w)
        return heatmaps, weights

    def decode(self, heatmaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Heatmaps (N, K, h, w) or (K, h, w) -> keypoints (N, K, 2) in input-crop pixels and
        confidences (N, K) (the heatmap maxima)."""
        hm = np.asarray(heatmaps, dtype=np.float32)
        single = hm.ndim == 3
        if single:
            hm = hm[None]
        uv, maxvals = dark_decode(hm, self.blur_kernel)
        xy = self.to_input(uv)
        if single:
            return xy[0], maxvals[0]
        return xy, maxvals


def flip_heatmaps(heatmaps: np.ndarray, flip_permutation: np.ndarray) -> np.ndarray:
    """Heatmaps (N, K, h, w) of a horizontally flipped crop -> heatmaps of the original crop."""
    return heatmaps[:, flip_permutation, :, ::-1]
