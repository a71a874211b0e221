"""The top-down keypoint geometry shared by training, evaluation, export and the edge node: a
box to its crop, the crop to the heatmaps, the heatmaps back to keypoints (numpy and OpenCV
only, so the runtime has it without torch; training.codec and training.transforms call it).

Coordinates: pixel centres at integer coordinates. A COCO box [x, y, w, h] has its centre at
(x + w/2 - 0.5, y + h/2 - 0.5). A heatmap cell u at stride s covers crop pixels [s*u, s*u + s),
so its centre is at crop pixel (u + 0.5) * s - 0.5. With that convention a horizontal flip of
the crop is exactly a flip of the heatmap, which the flip test relies on.

Decoding is argmax, then DARK sub-pixel refinement (Zhang et al. 2020, "Distribution-Aware
Coordinate Representation for Human Pose Estimation": Gaussian modulation of the heatmap, then
a second-order Taylor step on its logarithm at the maximum), in vectorised numpy because no
maintained library exposes it without a framework registry.
"""
from __future__ import annotations

import cv2
import numpy as np

# cos and sin of 0, 90, 180 and 270 degrees, exactly.
QUARTER_TURNS = ((1, 0), (0, 1), (-1, 0), (0, -1))
CV_MAX_CHANNELS = 512  # cv2.GaussianBlur takes at most this many channels in one call


def box_center_size(box, crop, turn: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """COCO box [x, y, w, h] -> centre (2,) and crop size (2,) (w, h) at `crop.aspect_ratio`
    (w / h) with `crop.padding` applied; `crop` is anything with those two attributes (the
    runtime's KeypointCard, training's CropConfig). After an odd number of quarter turns the
    box's width runs along the crop's height, so the box is fitted with its sides swapped (the
    centre stays the box's)."""
    x, y, w, h = (float(v) for v in box)
    center = np.array([x + w / 2 - 0.5, y + h / 2 - 0.5])
    w, h = max(w, 1.0), max(h, 1.0)
    if turn % 2:
        w, h = h, w
    if w / h > crop.aspect_ratio:
        h = w / crop.aspect_ratio
    else:
        w = h * crop.aspect_ratio
    return center, np.array([w, h]) * crop.padding


def crop_affine(center: np.ndarray, size: np.ndarray, out_w: int, out_h: int, turn: int = 0,
                rotation_deg: float = 0.0) -> np.ndarray:
    """(2, 3) affine from image pixels to crop pixels: `size` (w, h) around `center` onto an
    out_w x out_h crop, rotated counter-clockwise in the image about the centre by `turn`
    quarter turns plus `rotation_deg` degrees.

    Quarter turns alone take cos and sin from QUARTER_TURNS, so a turned crop is an exact
    rotation of the unturned one (the edge node's turned crops); any `rotation_deg` (training's
    augmentation, which passes its turns in it) goes through np.cos and np.sin."""
    s = out_w / size[0]
    if rotation_deg:
        a = np.deg2rad(rotation_deg + 90.0 * turn)
        c, si = np.cos(a) * s, np.sin(a) * s
        A2 = np.array([[c, si], [-si, c]])
    else:
        c, si = QUARTER_TURNS[int(turn) % 4]
        A2 = s * np.array([[c, si], [-si, c]], float)
    out_center = np.array([(out_w - 1) / 2, (out_h - 1) / 2])
    return np.hstack([A2, (out_center - A2 @ center)[:, None]])


def crop_to_heatmap(xy: np.ndarray, stride: int) -> np.ndarray:
    """Crop pixel coordinates -> heatmap cell coordinates."""
    return (np.asarray(xy, float) + 0.5) / stride - 0.5


def heatmap_to_crop(uv: np.ndarray, stride: int) -> np.ndarray:
    """Heatmap cell coordinates -> crop pixel coordinates."""
    return (np.asarray(uv, float) + 0.5) * stride - 0.5


def dark_decode(heatmaps: np.ndarray, blur_kernel: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N, K, h, w) heatmaps -> (N, K, 2) heatmap coordinates (u, v) and (N, K) maxima.

    Argmax, then DARK's Newton step on the log-heatmap (kept only where the Hessian is
    negative definite, clipped to one cell); with `blur_kernel` (odd; 0: none), the step is
    taken on the heatmap blurred and rescaled to its maximum first (DARK's modulation, for
    noisy network outputs), as the model card's output.blur_kernel says."""
    hm = np.asarray(heatmaps, np.float32)
    n, k, h, w = hm.shape
    flat = hm.reshape(n, k, -1)
    idx = flat.argmax(-1)
    conf = np.take_along_axis(flat, idx[..., None], -1)[..., 0]
    py, px = idx // w, idx % w
    taylor = _modulate(hm, blur_kernel) if blur_kernel else hm
    logh = np.pad(np.log(np.maximum(taylor, 1e-10)).reshape(n * k, h, w), ((0, 0), (1, 1), (1, 1)), mode="edge")
    b, y, x = np.arange(n * k), py.reshape(-1) + 1, px.reshape(-1) + 1

    def at(dy, dx):
        return logh[b, y + dy, x + dx]

    dx, dy = 0.5 * (at(0, 1) - at(0, -1)), 0.5 * (at(1, 0) - at(-1, 0))
    dxx, dyy = at(0, 1) - 2 * at(0, 0) + at(0, -1), at(1, 0) - 2 * at(0, 0) + at(-1, 0)
    dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    det = dxx * dyy - dxy ** 2
    # A maximum has a negative-definite Hessian; elsewhere (flat or border) keep the argmax.
    ok = (det > 1e-12) & (dxx < 0)
    safe = np.where(ok, det, 1.0)
    ox = np.where(ok, -(dyy * dx - dxy * dy) / safe, 0.0)
    oy = np.where(ok, -(dxx * dy - dxy * dx) / safe, 0.0)
    off = np.clip(np.stack([ox, oy], -1), -1.0, 1.0).reshape(n, k, 2)
    return np.stack([px, py], -1) + off, conf


def _modulate(hm: np.ndarray, kernel: int) -> np.ndarray:
    """DARK's distribution modulation: each map Gaussian-blurred (zero border) and rescaled to
    its own maximum, the N x K maps as the channels of as few cv2 calls as it takes."""
    n, k, h, w = hm.shape
    maps = hm.reshape(n * k, h, w)
    out = np.empty_like(maps)
    for start in range(0, n * k, CV_MAX_CHANNELS):
        part = maps[start:start + CV_MAX_CHANNELS]
        blurred = cv2.GaussianBlur(np.ascontiguousarray(part.transpose(1, 2, 0)), (kernel, kernel), 0,
                                   borderType=cv2.BORDER_CONSTANT).reshape(h, w, -1).transpose(2, 0, 1)
        scale = part.reshape(len(part), -1).max(1) / np.maximum(blurred.reshape(len(part), -1).max(1), 1e-10)
        out[start:start + CV_MAX_CHANNELS] = blurred * scale[:, None, None]
    return np.maximum(out, 1e-10).reshape(n, k, h, w)
