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

from pathlib import Path

import cv2
import numpy as np

# The card's typed view and its reader are the contract's (edgemap.model_card); load_card and
# read_card_json keep their names here for the edge node's callers.
from edgemap.model_card import KeypointCard, ModelCardError  # noqa: F401
from edgemap.model_card import load_keypoint_card as load_card
from edgemap.model_card import read_card as read_card_json  # noqa: F401
from edgemap.schema import pair_permutation
from edgemap.topdown import box_center_size, crop_affine, dark_decode, heatmap_to_crop

PROVIDER_ORDER = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")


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
        self.threads = threads  # onnxruntime's intra-op threads (0: its default), also its turn model's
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
