"""Turn model inference: which quarter turn makes each object upright in its crop.

A keypoint network trained on upright objects (nearly all of them stand) cannot read an object
that lies on its side: the chair's seat is a vertical plane, its back points sideways. Turned
by the right multiple of 90 degrees about the box centre, such an object looks like an upright
one seen with the camera rolled, which the network knows. The turn model (training.orientation)
classifies each box into turn 0, 1, 2 or 3 (counter-clockwise quarter turns in the image, the
convention of edgemap.topdown.crop_affine); the keypoint model then crops with that turn.

Card fields (MODEL.json beside MODEL.onnx): type "turn", class, input_width, input_height,
color_order, mean, std (0-1 scale), crop.padding. Output: logits (N, 4).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from edgemap.model_card import TurnCard, load_turn_card  # noqa: F401  (the card reader is the contract's)
from runtime.edge.keypoints import pick_providers
from edgemap.topdown import crop_affine

NUM_TURNS = 4


def square_crop_affine(box, card: TurnCard) -> np.ndarray:
    """The turn model's crop: a square around the box's longer side times the padding, so that
    every turn of the object fits the same crop."""
    x, y, w, h = (float(v) for v in box)
    side = max(w, h, 1.0) * card.padding
    center = np.array([x + w / 2 - 0.5, y + h / 2 - 0.5])
    return crop_affine(center, np.array([side, side * card.input_height / card.input_width]),
                       card.input_width, card.input_height)


def softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(-1, keepdims=True)


class TurnModel:
    """An exported turn model; `predict(image, boxes)` -> turns (N,) and probabilities (N, 4)."""

    def __init__(self, onnx_path: str | Path, card_path: str | Path | None = None, threads: int = 0,
                 min_prob: float | None = None):
        import onnxruntime as ort

        self.path = Path(onnx_path)
        self.card = load_turn_card(card_path or self.path.with_suffix(".json"))
        # A turn other than 0 is taken only at this probability or more: a wrong turn costs an
        # upright object all its keypoints, a missed one costs a lying object nothing it had.
        self.min_prob = self.card.min_prob if min_prob is None else float(min_prob)
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        self.session = ort.InferenceSession(str(self.path), opts, providers=pick_providers(ort.get_available_providers()))
        self.input_name = self.session.get_inputs()[0].name

    def crops(self, image_rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        c = self.card
        img = image_rgb if c.color_order == "RGB" else image_rgb[..., ::-1]
        batch = np.stack([cv2.warpAffine(img, square_crop_affine(b, c), (c.input_width, c.input_height),
                                         flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                          for b in boxes]).astype(np.float32).transpose(0, 3, 1, 2)
        batch /= np.float32(255.0)
        batch -= np.asarray(c.mean, np.float32)[:, None, None]
        batch /= np.asarray(c.std, np.float32)[:, None, None]
        return np.ascontiguousarray(batch)

    def probabilities(self, image_rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        boxes = np.asarray(boxes, float).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros((0, NUM_TURNS))
        logits = self.session.run(None, {self.input_name: self.crops(image_rgb, boxes)})[0]
        return softmax(np.asarray(logits, np.float64))

    def predict(self, image_rgb: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs = self.probabilities(image_rgb, boxes)
        return choose_turns(probs, self.min_prob), probs


def choose_turns(probs: np.ndarray, min_prob: float = 0.5) -> np.ndarray:
    """(N, 4) turn probabilities -> (N,) turns: the most probable one, or 0 where that is not
    turn 0 and its probability is under `min_prob`."""
    best = probs.argmax(-1) if len(probs) else np.zeros(0, int)
    keep = (best == 0) | (probs[np.arange(len(best)), best] >= min_prob)
    return np.where(keep, best, 0).astype(int)
