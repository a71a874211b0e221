"""The edge's view of the static scene: a low-resolution, labelled depth image (StaticPacket).

From a frame's depth: the pixels of the detected objects and of people are cleared (people are
unknown space, not free space: a cleared pixel is no measurement at all), the depth is
downsampled by `stride` (the pixel at the centre of each cell; a cell that touches a cleared
pixel is cleared), and every remaining pixel gets a class from geometry against the floor
plane the node already estimates:

- floor: within `floor_margin` of the floor plane, or facing up within twice that (margins
  grow with the square of the range beyond 3 m, up to 3x, as depth noise does);
- ceiling: facing down, at least `ceiling_min_height` above the floor;
- wall: on a large vertical plane (RANSAC on the points above the floor) that reaches
  `wall_min_height` above the floor and spans `wall_min_extent` along it;
- other: the rest (furniture, clutter).

A segmentation network with static classes (its card lists floor, wall or ceiling) labels
the pixels instead: its floor, wall and ceiling as they are, everything else "other"
(scene_labels). The published 4-class network names none of them, so geometry labels its views.

Sending: a view is made at most every `period_s` of stamps, and sent only when it differs
from the last one sent (more than `change_fraction` of its measured pixels are new or moved by
more than `change_m`, growing with range as the margins do) or `keepalive_s` has passed since:
a static camera looking at a static room sends a view every keepalive, a moved chair or a
person who walks away sends one at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from runtime.transport import STATIC_LABELS, StaticPacket

FLOOR, WALL, CEILING, OTHER = (STATIC_LABELS.index(n) for n in ("floor", "wall", "ceiling", "other"))


@dataclass
class StaticCloudConfig:
    period_s: float = 1.0  # s of frame stamps between two looks at the view
    keepalive_s: float = 10.0  # s, a view is sent at least this often (0: every look)
    change_fraction: float = 0.02  # share of the view's pixels that must change to send before the keepalive
    change_m: float = 0.05  # m, a pixel whose depth moves more than this (x the range factor) has changed
    stride: int = 4  # px, downsampling of the depth (4: 160 x 120 from 640 x 480)
    mask_margin_px: int = 4  # px, object and person masks grow by this before they clear the depth
    floor_margin: float = 0.05  # m
    ceiling_min_height: float = 1.9  # m above the floor
    wall_min_height: float = 1.8  # m above the floor, reached by a wall plane's points
    wall_min_extent: float = 1.0  # m, horizontal span of a wall plane's points
    wall_distance: float = 0.05  # m, RANSAC inlier distance
    wall_iterations: int = 200
    max_walls: int = 6


class StaticCloud:
    """Makes one sensor's StaticPacket: looks every `period_s` of stamps, sends on change or
    keepalive (module docstring); `make` returns None when nothing is sent."""

    def __init__(self, cfg: StaticCloudConfig, seed: int = 0):
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self._last_stamp: float | None = None  # the last look
        self._sent: tuple[float, np.ndarray] | None = None  # (stamp, depth) of the last view sent
        self.looks = self.sent = 0

    def due(self, stamp: float) -> bool:
        last = self._last_stamp
        return last is None or stamp - last >= self.cfg.period_s - 1e-6 or stamp < last

    def make(self, frame, exclude: np.ndarray | None, plane: np.ndarray | None,
             scene: np.ndarray | None = None) -> StaticPacket | None:
        """frame: runtime.sources.Frame (depth already range-checked); exclude: (H, W) bool
        pixels of objects and people; plane: (4,) floor in the camera frame, n up, or None;
        scene: (H, W) uint8 STATIC_LABELS index per pixel from the segmenter (scene_labels),
        None to label by geometry."""
        if not self.due(frame.stamp):
            return None
        self._last_stamp = float(frame.stamp)
        self.looks += 1
        depth, K = downsample(frame.depth_m, frame.K, exclude, self.cfg.stride, self.cfg.mask_margin_px)
        if not self._should_send(float(frame.stamp), depth):
            return None
        self._sent = (float(frame.stamp), depth)
        self.sent += 1
        labels = self.label(depth, K, plane) if scene is None else sample_cells(scene, self.cfg.stride, depth.shape)
        return StaticPacket(int(frame.sensor_id), int(frame.seq), float(frame.stamp), depth, labels, K)

    def _should_send(self, stamp: float, depth: np.ndarray) -> bool:
        c = self.cfg
        if self._sent is None or c.keepalive_s <= 0 or stamp < self._sent[0] or depth.shape != self._sent[1].shape:
            return True
        if stamp - self._sent[0] >= c.keepalive_s - 1e-6:
            return True
        return view_change(self._sent[1], depth, c.change_m) > c.change_fraction

    def label(self, depth: np.ndarray, K: np.ndarray, plane: np.ndarray | None) -> np.ndarray:
        labels = np.full(depth.shape, OTHER, np.uint8)
        if plane is None:
            return labels
        c = self.cfg
        P = grid_points(depth, K)
        valid = depth > 0
        scale = np.linalg.norm(plane[:3])
        up = plane[:3] / scale
        height = P @ up + plane[3] / scale
        normals, has_normal = grid_normals(P, valid)
        facing = normals @ up  # 1: faces up, -1: faces down, 0: vertical
        # Depth noise grows with the square of the range: so do the margins (up to 3x at 5 m).
        noise = np.clip((depth / 3.0) ** 2, 1.0, 3.0)
        labels[valid & ((np.abs(height) <= c.floor_margin * noise)
                        | (has_normal & (facing > 0.9) & (np.abs(height) <= 2 * c.floor_margin * noise)))] = FLOOR
        labels[valid & has_normal & (facing < -0.8) & (height >= c.ceiling_min_height)] = CEILING
        rest = valid & (labels == OTHER) & (height > c.floor_margin)
        labels[self._walls(P, height, rest, up, c.wall_distance * noise)] = WALL
        return labels

    def _walls(self, P, height, candidates, up, tolerance) -> np.ndarray:
        """Pixels on large vertical planes: RANSAC whose hypotheses are two sampled points and
        the vertical (a vertical plane through both), so noisy normals at range do not matter
        (Open3D's segment_plane fits any plane, with no verticality constraint)."""
        c = self.cfg
        out = np.zeros(candidates.shape, bool)
        idx = np.flatnonzero(candidates)
        pts, hgt, tol = P.reshape(-1, 3)[idx], height.reshape(-1)[idx], tolerance.reshape(-1)[idx]
        for _ in range(c.max_walls):
            if len(idx) < 10:
                break
            i, j = self.rng.integers(0, len(idx), (2, c.wall_iterations))
            n = np.cross(pts[j] - pts[i], up)
            norm = np.linalg.norm(n, axis=1)
            good = norm > 0.2  # the two points at least 20 cm apart across
            if not good.any():
                break
            n = n[good] / norm[good, None]
            d = -np.einsum("ij,ij->i", n, pts[i[good]])
            inl = np.abs(pts @ n.T + d) < tol[:, None]
            best = int(np.argmax(inl.sum(0)))
            members = inl[:, best]
            if not self._is_wall(pts[members], hgt[members], n[best], up):
                break
            out.reshape(-1)[idx[members]] = True
            idx, pts, hgt, tol = idx[~members], pts[~members], hgt[~members], tol[~members]
        return out

    def _is_wall(self, pts, hgt, n, up) -> bool:
        if len(pts) < 10 or hgt.max() < self.cfg.wall_min_height:
            return False
        along = np.cross(n, up)
        return float(np.ptp(pts @ along)) >= self.cfg.wall_min_extent


def view_change(before: np.ndarray, now: np.ndarray, change_m: float) -> float:
    """Share of `now`'s measured pixels that `before` did not have or that moved by more than
    change_m (x the range factor of the labels' margins). Pixels measured before and cleared
    now (a person stepped in front) are no change: nothing new is known about them."""
    valid = now > 0
    if not valid.any():
        return 0.0
    tol = change_m * np.clip((now / 3.0) ** 2, 1.0, 3.0)
    changed = valid & ((before <= 0) | (np.abs(now - before) > tol))
    return float(changed.sum() / valid.sum())


def scene_labels(classes, labels: np.ndarray) -> np.ndarray | None:
    """(H, W) STATIC_LABELS indices from a segmenter's labels (indices into its `classes`): its
    floor, wall and ceiling as they are, every other class "other". None when the segmenter has
    none of the static classes (the view is then labelled by geometry)."""
    if not any(c in STATIC_LABELS and c != "other" for c in classes):
        return None
    table = np.array([STATIC_LABELS.index(c) if c in STATIC_LABELS else OTHER for c in classes], np.uint8)
    return table[labels]


def sample_cells(image: np.ndarray, stride: int, shape: tuple[int, int]) -> np.ndarray:
    """The centre pixel of every `stride` cell (as downsample samples the depth), (h, w) = shape."""
    s = max(1, int(stride))
    h, w = shape
    return np.ascontiguousarray(image[s // 2:h * s:s, s // 2:w * s:s])


def downsample(depth_m: np.ndarray, K: np.ndarray, exclude: np.ndarray | None, stride: int,
               margin_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) depth at every `stride`-th pixel (cell centres), zero in cells that touch an
    excluded pixel (grown by margin_px), and the K of that image."""
    s = max(1, int(stride))
    h, w = depth_m.shape[0] // s, depth_m.shape[1] // s
    out = depth_m[s // 2:h * s:s, s // 2:w * s:s].astype(np.float32, copy=True)
    if exclude is not None and exclude.any():
        ex = exclude.astype(np.uint8)
        if margin_px > 0:
            ex = cv2.dilate(ex, np.ones((2 * margin_px + 1,) * 2, np.uint8))
        cells = ex[:h * s, :w * s].reshape(h, s, w, s).max(axis=(1, 3)) > 0
        out[cells] = 0
    Ks = np.array([[K[0, 0] / s, 0, (K[0, 2] - s // 2) / s], [0, K[1, 1] / s, (K[1, 2] - s // 2) / s], [0, 0, 1]])
    return out, Ks


def grid_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(h, w, 3) camera-frame points of a depth image (zeros where depth is 0)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)


def grid_normals(P: np.ndarray, valid: np.ndarray, max_step: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) unit normals from central differences of the point grid, facing the camera,
    and where they exist (both neighbours along each axis valid and within max_step m)."""
    n = np.zeros_like(P)
    ok = np.zeros(valid.shape, bool)
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    good = (valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1] & valid[1:-1, 1:-1]
            & (np.linalg.norm(du, axis=-1) < max_step) & (np.linalg.norm(dv, axis=-1) < max_step))
    c = np.cross(du, dv)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    good &= norm[..., 0] > 1e-12
    c = c / np.maximum(norm, 1e-12)
    toward = np.einsum("ijk,ijk->ij", c, P[1:-1, 1:-1]) > 0  # normals point back at the camera
    c[toward] *= -1
    n[1:-1, 1:-1], ok[1:-1, 1:-1] = c, good
    return n, ok
