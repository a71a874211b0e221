"""Overlay pictures: ground truth and predicted keypoints with the class skeleton."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edgemap.fileio import atomic_write_bytes
from edgemap.schema import ClassSchema

GT_COLOR = (60, 220, 60)  # BGR
PRED_COLOR = (40, 40, 240)


def draw_keypoints(image_bgr: np.ndarray, keypoints: np.ndarray, schema: ClassSchema, color,
                   min_score: float = 0.0, radius: int = 3) -> np.ndarray:
    """Draw (K, 3) keypoints [x, y, v or score] and the skeleton on a BGR image (in place)."""
    ok = keypoints[:, 2] > min_score
    pts = np.round(keypoints[:, :2]).astype(int)
    for a, b in schema.skeleton:
        if ok[a] and ok[b]:
            cv2.line(image_bgr, tuple(pts[a]), tuple(pts[b]), color, 1, cv2.LINE_AA)
    for i in np.nonzero(ok)[0]:
        cv2.circle(image_bgr, tuple(pts[i]), radius, color, -1, cv2.LINE_AA)
        cv2.putText(image_bgr, str(i), tuple(pts[i] + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, color, 1, cv2.LINE_AA)
    return image_bgr


def write_overlay(path: str | Path, image_bgr: np.ndarray, gt: np.ndarray | None, pred: np.ndarray,
                  schema: ClassSchema, bbox=None, scale_to: int = 480) -> Path:
    """Write GT (green) and prediction (red) over the image, enlarged so the short side is
    at least `scale_to` pixels for small images."""
    s = max(1.0, scale_to / min(image_bgr.shape[:2]))
    canvas = cv2.resize(image_bgr, None, fx=s, fy=s, interpolation=cv2.INTER_LINEAR)

    def scaled(kp):
        kp = kp.copy()
        kp[:, :2] = (kp[:, :2] + 0.5) * s - 0.5
        return kp

    if bbox is not None:
        x, y, w, h = (np.asarray(bbox, float) * s).round().astype(int)
        cv2.rectangle(canvas, (x, y), (x + w, y + h), (200, 200, 200), 1)
    if gt is not None:
        draw_keypoints(canvas, scaled(gt), schema, GT_COLOR)
    draw_keypoints(canvas, scaled(pred), schema, PRED_COLOR, min_score=0.1)
    ok, buf = cv2.imencode(Path(path).suffix or ".jpg", canvas)
    if not ok:
        raise ValueError(f"{path}: could not encode the overlay")
    return atomic_write_bytes(path, buf.tobytes())
