"""Top-down keypoint inference with ONNX Runtime, described by the model card beside MODEL.onnx.

Card fields read here (docs/formats/model_cards.md):
    class, keypoint_names, input_width, input_height, color_order ("RGB" or "BGR"),
    mean, std: pixel values are scaled to 0-1, then (x - mean) / std (3 numbers each;
        values above 1 are taken as 0-255 scale and divided by 255),
    crop: {padding: factor applied to the box after growing it to the aspect ratio,
           aspect_ratio: w / h (default input_width / input_height)},
    output: {type: "heatmaps", stride: 4} (heatmaps (N, K, H/stride, W/stride)),
    precision: fp32 | fp16 | int8.
Crops and decoding are edgemap.topdown's, the functions training and evaluation use too (numpy,
no torch): a box [x, y, w, h] has its centre at (x + w/2 - 0.5, y + h/2 - 0.5); heatmap cell u
maps to input pixel (u + 0.5) * stride - 0.5; sub-pixel refinement is DARK. With that convention
a horizontally mirrored crop's heatmaps, mirrored back and with left and right keypoints
swapped, line up exactly with the original's: the flip test averages the two.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from edgemap.fileio import FieldError, json_numbers
from edgemap.schema import pair_permutation
from edgemap.topdown import box_center_size, crop_affine, dark_decode, heatmap_to_crop

PROVIDER_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


class ModelCardError(FieldError):
    """A fault in a model card; names the card and the field."""


@dataclass
class KeypointCard:
    cls: str
    keypoint_names: list[str]
    input_width: int
    input_height: int
    color_order: str
    mean: np.ndarray  # (3,) 0-1 scale
    std: np.ndarray  # (3,) 0-1 scale
    padding: float
    aspect_ratio: float
    stride: int
    precision: str
    blur_kernel: int = 0  # DARK's Gaussian modulation before the Taylor step (0: none)
    flip_pairs: tuple[tuple[int, int], ...] | None = None  # given: trained on mirrored crops (flip test valid)
    upright_turns: bool = False  # trained on crops turned upright (crop.upright_turns): wants a turn model


def read_card_json(path: Path) -> dict:
    """A model card's JSON, or a ModelCardError that names the file."""
    try:
        card = json.loads(path.read_bytes())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelCardError(path, "-", f"cannot read the model card ({e})") from None
    if not isinstance(card, dict):
        raise ModelCardError(path, "-", "top level must be a JSON object")
    return card


def load_card(path: str | Path) -> KeypointCard:
    path = Path(path)
    c = read_card_json(path)

    def need(key, kind, node=c, name=None):
        v = node.get(key) if isinstance(node, dict) else None
        if not isinstance(v, kind) or isinstance(v, bool):
            raise ModelCardError(path, name or key, f"missing or not {kind}")
        return v

    w, h = need("input_width", int), need("input_height", int)
    if w < 1 or h < 1:
        raise ModelCardError(path, "input_width/input_height", f"{w}x{h}: must be positive")
    mean, std = need("mean", list), need("std", list)
    if not (json_numbers(mean) and json_numbers(std)):
        raise ModelCardError(path, "mean/std", "must hold only JSON numbers")
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    if mean.shape != (3,) or std.shape != (3,) or np.any(std <= 0):
        raise ModelCardError(path, "mean/std", "need 3 numbers each, std > 0")
    if mean.max() > 1.0 or std.max() > 1.0:  # given on the 0-255 scale
        mean, std = mean / 255.0, std / 255.0
    crop = c.get("crop", {}) or {}
    output = c.get("output", {}) or {}
    for name, node in (("crop", crop), ("output", output)):
        if not isinstance(node, dict):
            raise ModelCardError(path, name, "must be a JSON object")
    padding, aspect = crop.get("padding", 1.25), crop.get("aspect_ratio", w / h)
    stride = output.get("stride", 4)
    if not (json_numbers([padding, aspect]) and padding > 0 and aspect > 0):
        raise ModelCardError(path, "crop.padding/crop.aspect_ratio", "must be positive numbers")
    if not isinstance(stride, int) or isinstance(stride, bool) or stride < 1:
        raise ModelCardError(path, "output.stride", f"{stride!r} is not a positive integer")
    if output.get("type", "heatmaps") != "heatmaps":
        raise ModelCardError(path, "output.type", f"{output.get('type')!r}: only 'heatmaps' is supported")
    order = c.get("color_order", "RGB")
    if order not in ("RGB", "BGR"):
        raise ModelCardError(path, "color_order", f"{order!r} is not RGB or BGR")
    names = need("keypoint_names", list)
    return KeypointCard(need("class", str), names, w, h, order, mean, std, float(padding), float(aspect),
                        stride, str(c.get("precision", "fp32")),
                        _blur_kernel(path, output.get("blur_kernel", 0)), _flip_pairs(path, output.get("flip_pairs"), len(names)),
                        _flag(path, crop, "upright_turns", "crop.upright_turns"))


def _flag(path: Path, node: dict, key: str, name: str) -> bool:
    v = node.get(key, False)
    if not isinstance(v, bool):
        raise ModelCardError(path, name, f"{v!r} is not true or false")
    return v


def _flip_pairs(path: Path, v, k: int) -> tuple[tuple[int, int], ...] | None:
    if v is None:
        return None
    ok = isinstance(v, list) and all(isinstance(p, list) and len(p) == 2 and all(
        isinstance(i, int) and not isinstance(i, bool) and 0 <= i < k for i in p) for p in v)
    if not ok or len({i for p in v for i in p}) != 2 * len(v):
        raise ModelCardError(path, "output.flip_pairs", f"{v!r} is not a list of disjoint [i, j] keypoint index pairs")
    return tuple((a, b) for a, b in v)


def _blur_kernel(path: Path, v) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0 or (v and v % 2 == 0):
        raise ModelCardError(path, "output.blur_kernel", f"{v!r} is not 0 or an odd kernel size")
    return v


def pick_providers(available: list[str]) -> list[str]:
    """TensorRT, then CUDA, then CPU: those of them that this onnxruntime build has."""
    chosen = [p for p in PROVIDER_ORDER if p in available]
    return chosen or list(available)


class KeypointModel:
    """An exported keypoint network and its card; `predict(image, boxes)` -> keypoints."""

    def __init__(self, onnx_path: str | Path, card_path: str | Path | None = None, threads: int = 0):
        import onnxruntime as ort

        self.path = Path(onnx_path)
        self.card = load_card(card_path or self.path.with_suffix(".json"))
        opts = ort.SessionOptions()
        # Tiny heatmap values become denormal floats, which are many times slower on CPUs.
        opts.add_session_config_entry("session.set_denormal_as_zero", "1")
        if threads:
            opts.intra_op_num_threads = threads
        self.session = ort.InferenceSession(str(self.path), opts, providers=pick_providers(ort.get_available_providers()))
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_dtype = np.float16 if "float16" in inp.type else np.float32
        # Output channel i of a mirrored crop is keypoint flip_permutation[i] of the original;
        # None when the card gives no flip_pairs (a model not trained on mirrored crops).
        pairs = self.card.flip_pairs
        self.flip_permutation = None if pairs is None else pair_permutation(len(self.card.keypoint_names), pairs)

    @property
    def cls(self) -> str:
        return self.card.cls


    def crops(self, image_rgb: np.ndarray, boxes: np.ndarray,
              turns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3, H, W) normalised input batch and (N, 2, 3) image -> crop affines; each crop
        turned by its entry of `turns` (quarter turns, see runtime.edge.orientation)."""
        c = self.card
        img = image_rgb if c.color_order == "RGB" else image_rgb[..., ::-1]
        batch = np.empty((len(boxes), 3, c.input_height, c.input_width), np.float32)
        affines = np.empty((len(boxes), 2, 3))
        mean, std = (np.asarray(v, np.float32)[:, None, None] for v in (c.mean, c.std))
        turns = np.zeros(len(boxes), int) if turns is None else np.asarray(turns, int)
        for i, (box, turn) in enumerate(zip(boxes, turns)):
            center, size = box_center_size(box, c, turn)
            M = crop_affine(center, size, c.input_width, c.input_height, turn)
            crop = cv2.warpAffine(img, M, (c.input_width, c.input_height), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT)
            affines[i] = M
            batch[i] = crop.transpose(2, 0, 1)  # channels first, then /255, -mean, /std in place
        # The same float32 operations per element as on each crop, once over the whole batch.
        batch /= np.float32(255.0)
        batch -= mean
        batch /= std
        return batch, affines

    def predict(self, image_rgb: np.ndarray, boxes: np.ndarray, flip_test: bool = False,
                turns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """image (H, W, 3) uint8 RGB, boxes (N, 4) COCO [x, y, w, h] -> keypoints (N, K, 2) in
        image pixels and confidences (N, K) (heatmap maxima).

        flip_test: also run the mirrored crops (one batch of 2N) and average the heatmaps, as
        training.evaluate --flip-test does (SimpleBaseline's test-time flip); twice the network
        time for a few OKS AP points (the zoo cards give both figures). Only for models whose
        card has output.flip_pairs; for others it is ignored.

        turns: (N,) quarter turns to crop each box with (runtime.edge.orientation.TurnModel); a card
        with crop.upright_turns was trained on crops turned upright so. Keypoints come back
        in the unturned image either way.
        """
        boxes = np.asarray(boxes, float).reshape(-1, 4)
        k = len(self.card.keypoint_names)
        if len(boxes) == 0:
            return np.zeros((0, k, 2)), np.zeros((0, k))
        batch, affines = self.crops(image_rgb, boxes, turns)
        perm = self.flip_permutation if flip_test else None
        if perm is not None:
            batch = np.concatenate([batch, batch[..., ::-1]])
        heatmaps = self.session.run(None, {self.input_name: np.asarray(batch, self.input_dtype)})[0]
        heatmaps = np.asarray(heatmaps, np.float32)
        if perm is not None:
            n = len(boxes)
            heatmaps = 0.5 * (heatmaps[:n] + heatmaps[n:, perm, :, ::-1])
        uv, conf = dark_decode(heatmaps, self.card.blur_kernel)
        xy_crop = heatmap_to_crop(uv, self.card.stride)
        out = np.empty_like(xy_crop)
        for i, M in enumerate(affines):
            Minv = cv2.invertAffineTransform(M)
            out[i] = xy_crop[i] @ Minv[:, :2].T + Minv[:, 2]
        return out, conf.astype(float)
