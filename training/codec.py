"""The one heatmap codec used by training, evaluation and (through the model card) the runtime.

Coordinates: pixel centres at integer coordinates in the input crop. A heatmap cell (u, v) at
stride s covers input pixels [s*u, s*u + s), so its centre is at x = (u + 0.5) * s - 0.5. With
that convention a horizontal flip of the crop is exactly a flip of the heatmap, which the
flip test relies on.

encode(): an unnormalised Gaussian (peak 1) centred at the sub-pixel keypoint position.
decode(): argmax, then DARK sub-pixel refinement (Zhang et al. 2020: second-order Taylor
expansion of the log-heatmap at the maximum), written here in vectorised numpy because no
maintained library exposes it without a framework registry.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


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
        return (np.asarray(xy, float) + 0.5) / self.stride - 0.5

    def to_input(self, uv: np.ndarray) -> np.ndarray:
        return (np.asarray(uv, float) + 0.5) * self.stride - 0.5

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
        n, k, h, w = hm.shape
        flat = hm.reshape(n, k, -1)
        idx = flat.argmax(-1)
        maxvals = np.take_along_axis(flat, idx[..., None], -1)[..., 0]
        uv = np.stack([idx % w, idx // w], -1).astype(np.float64)
        uv += self._dark_offsets(hm, idx // w, idx % w)
        xy = self.to_input(uv)
        if single:
            return xy[0], maxvals[0]
        return xy, maxvals

    def _dark_offsets(self, hm: np.ndarray, py: np.ndarray, px: np.ndarray) -> np.ndarray:
        """Sub-pixel offsets (N, K, 2) from the Taylor expansion of log(heatmap) at (py, px)."""
        n, k, h, w = hm.shape
        if self.blur_kernel:
            hm = self._modulate(hm)
        logh = np.log(np.maximum(hm, 1e-10)).reshape(n * k, h, w)
        logh = np.pad(logh, ((0, 0), (1, 1), (1, 1)), mode="edge")
        b = np.arange(n * k)
        y, x = py.reshape(-1) + 1, px.reshape(-1) + 1

        def at(dy, dx):
            return logh[b, y + dy, x + dx]

        dx = 0.5 * (at(0, 1) - at(0, -1))
        dy = 0.5 * (at(1, 0) - at(-1, 0))
        dxx = at(0, 1) - 2 * at(0, 0) + at(0, -1)
        dyy = at(1, 0) - 2 * at(0, 0) + at(-1, 0)
        dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
        det = dxx * dyy - dxy ** 2
        # A maximum has a negative-definite Hessian; elsewhere (flat or border) keep the argmax.
        ok = (det > 1e-12) & (dxx < 0)
        safe = np.where(ok, det, 1.0)
        ox = np.where(ok, -(dyy * dx - dxy * dy) / safe, 0.0)
        oy = np.where(ok, -(dxx * dy - dxy * dx) / safe, 0.0)
        off = np.clip(np.stack([ox, oy], -1), -1.0, 1.0)
        return off.reshape(n, k, 2)

    def _modulate(self, hm: np.ndarray) -> np.ndarray:
        """DARK's distribution modulation: Gaussian blur, rescaled to the original maximum."""
        n, k, h, w = hm.shape
        out = np.empty_like(hm)
        for i in range(n):
            for j in range(k):
                m = hm[i, j].max()
                blurred = cv2.GaussianBlur(hm[i, j], (self.blur_kernel, self.blur_kernel), 0,
                                           borderType=cv2.BORDER_CONSTANT)
                out[i, j] = blurred * (m / max(blurred.max(), 1e-10))
        return np.maximum(out, 1e-10)


def flip_heatmaps(heatmaps: np.ndarray, flip_permutation: np.ndarray) -> np.ndarray:
    """Heatmaps (N, K, h, w) of a horizontally flipped crop -> heatmaps of the original crop."""
    return heatmaps[:, flip_permutation, :, ::-1]
