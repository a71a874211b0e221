"""Top-down crop geometry, augmentation and the symmetry rule for flipped crops.

Crops: a box is grown to the input aspect ratio, scaled by the padding factor, and warped to
the input size with cv2.warpAffine (optionally rotated about its centre), by
edgemap.topdown.box_center_size and crop_affine, the edge node's own crop. Photometric
augmentation, blur, noise, JPEG artefacts and occlusion come from albumentations; each sample
seeds it from the sample's own numpy Generator, so every draw is reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass

import albumentations as A
import cv2
import numpy as np

from edgemap.schema import ClassSchema, symmetry_order

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class CropConfig:
    input_width: int
    input_height: int
    padding: float = 1.25

    @property
    def aspect_ratio(self) -> float:
        """width / height of the crop."""
        return self.input_width / self.input_height


@dataclass
class AugmentConfig:
    """Geometric and photometric augmentation, each probability in [0, 1]."""

    flip_prob: float = 0.5
    scale: float = 0.25  # crop size multiplied by a factor in [1 - scale, 1 + scale]
    rotation_deg: float = 30.0
    rotation_prob: float = 0.6
    shift: float = 0.1  # box centre jitter, fraction of the box size
    color_prob: float = 0.8
    blur_prob: float = 0.2
    noise_prob: float = 0.2
    jpeg_prob: float = 0.3
    occlusion_prob: float = 0.3
    # Resolution loss: the crop shrunk by a factor in downscale_range and enlarged back. Far
    # objects (corner cameras, 2-6 m) arrive at a fraction of the rendered close-ups' pixels
    # and are upsampled to the network's input (docs/training.md, augmentation). 0: off.
    downscale_prob: float = 0.0
    downscale_range: tuple[float, float] = (0.2, 0.5)

    def __post_init__(self):
        for name, value in vars(self).items():
            if name.endswith("_prob") and not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"training config: field 'augment.{name}': must be in [0, 1], got {value!r}")
        lo_hi = list(self.downscale_range) if isinstance(self.downscale_range, (list, tuple)) else []
        if len(lo_hi) != 2 or not 0.0 < float(lo_hi[0]) <= float(lo_hi[1]) < 1.0:
            raise ValueError("training config: field 'augment.downscale_range': must be [low, high] with "
                             f"0 < low <= high < 1, got {self.downscale_range!r}")


def upright_turn(ann: dict, image: dict, schema: ClassSchema) -> int | None:
    """The quarter turns (0-3, each 90 degrees counter-clockwise in the image, as
    edgemap.topdown.crop_affine turns) that bring the object's up axis, projected into the image
    at the object, closest to the image's up. 0 for an upright object seen by a level camera; 1
    for an object lying with its top to the right. None when the annotation has no 3D label or
    the image no K.

    An object whose up axis points along the viewing ray has no image direction to turn by;
    it gets 0."""
    frame, K = labelled_frame(ann, schema), image.get("K")
    if frame is None or K is None:
        return None
    R, t = frame
    K = np.asarray(K, float).reshape(3, 3)
    p0, p1 = K @ t, K @ (t + 0.25 * R[:, 2])
    if p0[2] <= 1e-6 or p1[2] <= 1e-6:
        return 0
    return turn_of_direction(p1[:2] / p1[2] - p0[:2] / p0[2])


def turn_of_direction(d: np.ndarray) -> int:
    """The quarter turns (counter-clockwise) that bring the image direction d = (dx, dy), y
    down, closest to straight up; 0 for a vector too short to have a direction."""
    if np.linalg.norm(d) < 1e-6:
        return 0
    angle = np.degrees(np.arctan2(d[0], -d[1]))  # 0: up, 90: right, as image directions
    return int(np.round(angle / 90.0)) % 4


def invert_affine(M: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(M)


def apply_affine(M: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(2, 3) affine on (N, 2) points."""
    return xy @ M[:, :2].T + M[:, 2]


def normalize(image_rgb: np.ndarray, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32: pixel/255, then (x - mean) / std."""
    x = image_rgb.astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def photometric(aug: AugmentConfig) -> A.Compose:
    """The albumentations pipeline for colour, blur, noise, JPEG and occlusion."""
    # Downscale only when on: every transform in the list draws from the pipeline's generator,
    # so one more (even at p=0) would change the augmentations of the recipes trained before it.
    downscale = [A.Downscale(scale_range=tuple(float(v) for v in aug.downscale_range),
                             interpolation_pair={"downscale": cv2.INTER_AREA, "upscale": cv2.INTER_LINEAR},
                             p=aug.downscale_prob)] if aug.downscale_prob > 0 else []
    return A.Compose([
        A.OneOf([
            A.RandomBrightnessContrast(brightness_limit=0.3, contrast_limit=0.3, p=1.0),
            A.HueSaturationValue(hue_shift_limit=10, sat_shift_limit=30, val_shift_limit=20, p=1.0),
        ], p=aug.color_prob),
        A.OneOf([A.GaussianBlur(blur_limit=(3, 5), p=1.0), A.MotionBlur(blur_limit=(3, 7), p=1.0)],
                p=aug.blur_prob),
        *downscale,
        A.GaussNoise(std_range=(0.02, 0.08), p=aug.noise_prob),
        A.ImageCompression(quality_range=(40, 95), p=aug.jpeg_prob),
        A.CoarseDropout(num_holes_range=(1, 3), hole_height_range=(0.1, 0.3), hole_width_range=(0.1, 0.3),
                        fill="random_uniform", p=aug.occlusion_prob),
    ])


def flip_keypoints(keypoints: np.ndarray, width: int, schema: ClassSchema) -> np.ndarray:
    """(K, 3) keypoints of a crop -> those of the horizontally flipped crop (x' = W - 1 - x),
    relabelled with the schema's flip permutation."""
    out = keypoints[schema.flip_permutation()].copy()
    out[:, 0] = np.where(out[:, 2] > 0, width - 1 - out[:, 0], out[:, 0])
    return out


def rule_labelling(R_cam_obj: np.ndarray, t_cam_obj: np.ndarray, symmetry: str) -> int:
    """The spec's symmetry rule in the camera frame: index k of the yaw rotation by 2*pi*k/n
    about the object's up axis (column 2 of R) whose rotated +x (column 0), projected on the
    floor plane, points most directly toward the camera (at the camera-frame origin).
    """
    n = symmetry_order(symmetry)
    up = R_cam_obj[:, 2] / np.linalg.norm(R_cam_obj[:, 2])

    def flat(v):
        v = v - up * (v @ up)
        return v / max(np.linalg.norm(v), 1e-9)

    to_cam = flat(-np.asarray(t_cam_obj, float))
    scores = []
    for k in range(n):
        a = 2 * np.pi * k / n
        scores.append(flat(R_cam_obj @ np.array([np.cos(a), np.sin(a), 0.0])) @ to_cam)
    return int(np.argmax(scores))


def labelled_frame(ann: dict, schema: ClassSchema) -> tuple[np.ndarray, np.ndarray] | None:
    """(R (3, 3), t (3,)): the labelled object axes (+x forward, +z up) and centre in the camera
    frame, from the annotation's optional 3D fields; None when it has neither.

    `keypoints_3d` (camera frame, label order) is preferred because it does not depend on the
    mesh file's frame: forward = front pair minus back pair, up = top quadrant minus the legs
    (tables). Otherwise `T_cam_object` is read assuming the mesh frame is canonical (+x
    forward, +z up), which holds for the project's own generated assets.
    """
    if "keypoints_3d" in ann and schema.num_keypoints >= 8:
        P = np.asarray(ann["keypoints_3d"], float).reshape(-1, 3)
        fwd = P[[0, 1]].mean(0) - P[[2, 3]].mean(0)
        up, centre = P[:4].mean(0) - P[4:8].mean(0), P[:4].mean(0)
    elif "T_cam_object" in ann:
        T = np.asarray(ann["T_cam_object"], float).reshape(4, 4)
        fwd, up, centre = T[:3, 0], T[:3, 2], T[:3, 3]
    else:
        return None
    z = up / np.linalg.norm(up)
    x = fwd - z * (fwd @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1), centre


def relabel_after_flip(keypoints: np.ndarray, schema: ClassSchema, symmetry: str,
                       frame: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Re-make the labelling of flipped (K, 3) keypoints (already permuted with the flip
    permutation) by the symmetry rule.

    `frame` is the unflipped labelled (R_cam_obj, t) (see `labelled_frame`); the rule is
    evaluated on its mirror image. Without it the flip permutation alone is kept: mirroring the
    camera frame preserves the angle between the object's forward axis and the direction to
    the camera, so a labelling made by the rule stays the rule's after the flip and the
    permutation (only exact ties could differ). With a frame this is checked, not assumed.
    """
    if symmetry == "none" or frame is None:
        return keypoints
    R, t = frame
    mirror = np.diag([-1.0, 1.0, 1.0])
    # The flip permutation swapped left and right, which is the object frame's y -> -y.
    k = rule_labelling(mirror @ R @ np.diag([1.0, -1.0, 1.0]), mirror @ t, symmetry)
    if k == 0:
        return keypoints
    quarter_turns = k * 4 // symmetry_order(symmetry)
    return keypoints[schema.yaw_permutation(quarter_turns)]


@dataclass
class SampleGeometry:
    """The random geometric draw for one training crop."""

    center: np.ndarray
    size: np.ndarray
    rotation_deg: float
    flip: bool


def draw_geometry(center: np.ndarray, size: np.ndarray, aug: AugmentConfig, rng: np.random.Generator) -> SampleGeometry:
    shift = rng.uniform(-aug.shift, aug.shift, 2) * size / 1.0
    scale = rng.uniform(1 - aug.scale, 1 + aug.scale)
    rot = rng.uniform(-aug.rotation_deg, aug.rotation_deg) if rng.random() < aug.rotation_prob else 0.0
    return SampleGeometry(center + shift, size * scale, float(rot), bool(rng.random() < aug.flip_prob))
