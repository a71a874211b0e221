"""Model cards: the JSON beside every published ONNX model (docs/formats/model_cards.md).

One reader and one writer for every stage that touches a card: the exporters write them, the
edge node, training's evaluator and importers, the system report and the zoo tools read them.

- `read_card(path)`: the card as a dict, a JSON object of a card version this code reads (major
  version 1, or none: turn cards carry none); a `ModelCardError` naming the file and the field
  otherwise. `read_card_beside(model)` reads MODEL.json beside MODEL.onnx.
- `write_card(path, card)`: atomic (edgemap.fileio), world-readable, JSON with indent 1 and a
  final newline: the bytes SHA256SUMS records.
- `kind_of(card)`: "keypoints", "segmentation" or "turn", by the card's `task` (and its file's
  name for cards written before `task` existed); `zoo_cards(folder)`: the cards whose model file
  is beside them, by kind, class and precision.
- Typed views for inference: `KeypointCard` (`load_keypoint_card`) and `TurnCard`
  (`load_turn_card`), each checking the fields it uses; `load_segmentation_card` checks what the
  segmenters read.
- `check_card(card)`: what a keypoint card must hold before it is published (SPEC_FIELDS).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgemap.fileio import FieldError, atomic_write_text, json_numbers

CARD_VERSION = "1.0"
READABLE_MAJOR = "1"
PRECISIONS = ("fp32", "fp16", "int8")
PRECISION_ORDER = {"fp32": 0, "fp16": 1, "int8": 2}
SEG_TASK = "semantic_segmentation"  # `task` of the segmentation model's cards
TURN_TASK = "upright_turn"  # `task` of the turn models' cards
KINDS = ("keypoints", "segmentation", "turn")

# Every field a keypoint card must have, as a dotted path into the card.
SPEC_FIELDS = (
    "class", "keypoint_names", "input_width", "input_height", "color_order", "mean", "std",
    "crop.padding", "crop.aspect_ratio", "output.type", "output.stride", "precision",
    "training_data.generator_version", "training_data.seed_range", "training_data.image_count",
    "metrics.oks_ap", "metrics.split", "latency", "machine",
)


class ModelCardError(FieldError):
    """A fault in a model card; names the card and the field."""


# ---------------------------------------------------------------- reading and writing
def card_path(model_path: str | Path) -> Path:
    """MODEL.json beside MODEL.onnx."""
    return Path(model_path).with_suffix(".json")


def read_card(path: str | Path) -> dict:
    """A card's JSON object, checked to be of a version this reader knows."""
    path = Path(path)
    card = _read_json(path)
    if not isinstance(card, dict):
        raise ModelCardError(path, "-", "top level must be a JSON object")
    return _checked_version(path, card)


def _read_json(path: Path):
    try:
        return json.loads(path.read_bytes())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelCardError(path, "-", f"cannot read the model card ({e})") from None


def _checked_version(path: Path, card: dict) -> dict:
    version = card.get("card_version")
    if version is not None and (not isinstance(version, str) or version.split(".")[0] != READABLE_MAJOR):
        raise ModelCardError(path, "card_version", f"{version!r}: this reader knows card version {READABLE_MAJOR}.x")
    return card


def read_card_beside(model_path: str | Path) -> dict:
    return read_card(card_path(model_path))


def write_card(path: str | Path, card: dict) -> Path:
    """Write `card` atomically, readable by everyone (published files are)."""
    path = Path(path)
    atomic_write_text(path, json.dumps(card, indent=1) + "\n")
    os.chmod(path, 0o644)
    return path


def kind_of(card: dict) -> str | None:
    """The kind of model a card describes ("keypoints", "segmentation", "turn"), or None for a
    JSON object that names no model of a known kind."""
    name = str(card.get("model_file", ""))
    if card.get("task") == SEG_TASK or name.startswith("seg"):
        return "segmentation"
    if card.get("task") == TURN_TASK or name.startswith("turn_"):
        return "turn"
    return "keypoints" if name.startswith("keypoints_") else None


def zoo_cards(folder: str | Path) -> list[dict]:
    """The cards in `folder` whose model file is there too, sorted by class, then fp32, fp16,
    int8. An unreadable JSON file raises ModelCardError; a JSON file that is not an object with
    a `model_file` is no card and is passed over."""
    folder = Path(folder)
    cards = []
    for path in sorted(folder.glob("*.json")):
        card = _read_json(path)
        if isinstance(card, dict) and "model_file" in card and (folder / str(card["model_file"])).is_file():
            cards.append(_checked_version(path, card))
    return sorted(cards, key=lambda c: (str(c.get("class", "")), PRECISION_ORDER.get(c.get("precision"), 3),
                                        str(c["model_file"])))


# ---------------------------------------------------------------- what a published card holds
def missing_fields(card: dict) -> list[str]:
    """The SPEC_FIELDS a card lacks (a dotted path that does not resolve)."""
    missing = []
    for path in SPEC_FIELDS:
        node = card
        for part in path.split("."):
            if not isinstance(node, dict) or part not in node:
                missing.append(path)
                break
            node = node[part]
    return missing


def check_card(card: dict, source: str = "model card") -> dict:
    missing = missing_fields(card)
    if missing:
        raise ValueError(f"{source}: fields missing from the model card: {', '.join(missing)}")
    return card


# ---------------------------------------------------------------- typed views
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


def load_keypoint_card(path: str | Path) -> KeypointCard:
    """The fields a keypoint network is run with, checked (mean and std given on the 0-255
    scale are taken to 0-1)."""
    path = Path(path)
    c = read_card(path)

    def need(key, kind, node=c, name=None):
        v = node.get(key) if isinstance(node, dict) else None
        if not isinstance(v, kind) or isinstance(v, bool):
            raise ModelCardError(path, name or key, f"missing or not {kind}")
        return v

    w, h = need("input_width", int), need("input_height", int)
    if w < 1 or h < 1:
        raise ModelCardError(path, "input_width/input_height", f"{w}x{h}: must be positive")
    mean, std = _mean_std(path, need("mean", list), need("std", list))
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
    order = _color_order(path, c)
    names = need("keypoint_names", list)
    return KeypointCard(need("class", str), names, w, h, order, mean, std, float(padding), float(aspect),
                        stride, str(c.get("precision", "fp32")),
                        _blur_kernel(path, output.get("blur_kernel", 0)), _flip_pairs(path, output.get("flip_pairs"), len(names)),
                        _flag(path, crop, "upright_turns", "crop.upright_turns"))


@dataclass
class TurnCard:
    cls: str
    input_width: int
    input_height: int
    color_order: str
    mean: np.ndarray
    std: np.ndarray
    padding: float
    min_prob: float = 0.5  # the probability a turn other than 0 needs (runtime.edge.orientation.choose_turns)


def load_turn_card(path: str | Path) -> TurnCard:
    """The fields a turn model is run with (card `type` "turn"), checked."""
    path = Path(path)
    c = read_card(path)
    if c.get("type") != "turn":
        raise ModelCardError(path, "type", f"{c.get('type')!r}: a turn model's card says 'turn'")
    for key in ("class", "input_width", "input_height", "mean", "std"):
        if key not in c:
            raise ModelCardError(path, key, "missing")
    mean, std = np.asarray(c["mean"], float), np.asarray(c["std"], float)
    if mean.shape != (3,) or std.shape != (3,) or np.any(std <= 0):
        raise ModelCardError(path, "mean/std", "need 3 numbers each, std > 0")
    order = _color_order(path, c)
    min_prob = c.get("min_prob", 0.5)
    if isinstance(min_prob, bool) or not isinstance(min_prob, (int, float)) or not 0.0 <= min_prob <= 1.0:
        raise ModelCardError(path, "min_prob", f"{min_prob!r} is not a probability")
    return TurnCard(str(c["class"]), int(c["input_width"]), int(c["input_height"]), order, mean, std,
                    float((c.get("crop") or {}).get("padding", 1.25)), float(min_prob))


def load_segmentation_card(path: str | Path) -> dict:
    """A segmentation (or detection) model's card, with integer input_width and input_height."""
    path = Path(path)
    card = read_card(path)
    for key in ("input_width", "input_height"):
        if not isinstance(card.get(key), int):
            raise ModelCardError(path, key, "missing or not an integer")
    return card


def _mean_std(path: Path, mean, std) -> tuple[np.ndarray, np.ndarray]:
    if not (json_numbers(mean) and json_numbers(std)):
        raise ModelCardError(path, "mean/std", "must hold only JSON numbers")
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    if mean.shape != (3,) or std.shape != (3,) or np.any(std <= 0):
        raise ModelCardError(path, "mean/std", "need 3 numbers each, std > 0")
    return mean, std


def _color_order(path: Path, c: dict) -> str:
    order = c.get("color_order", "RGB")
    if order not in ("RGB", "BGR"):
        raise ModelCardError(path, "color_order", f"{order!r} is not RGB or BGR")
    return order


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
