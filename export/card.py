"""Model cards: the JSON beside every exported model (docs/formats/model_cards.md).

A card says everything a reader needs to run the model without this repository's Python:
how to cut and normalise the input crop, what the output is and how to decode it, the
precision, what data trained it, and what was measured on which machine. The input and
output fields come from the checkpoint (training.model.checkpoint_card); this module adds
the rest; edgemap.model_card checks that nothing the spec asks for is missing and writes it.
"""
from __future__ import annotations

import json
from pathlib import Path

from export.onnx_export import BATCH_AXIS, INPUT_NAME, OUTPUT_NAME
from edgemap.fileio import sha256_file  # noqa: F401  (export.zoo and export.segmentation take it from here)
# The card format itself (version, required fields, reading, writing) is the contract's.
from edgemap.model_card import CARD_VERSION, PRECISIONS, SPEC_FIELDS, check_card, missing_fields  # noqa: F401

UNKNOWN = "unknown"

CROP_METHOD = ("box [x, y, w, h] -> centre (x + w/2 - 0.5, y + h/2 - 0.5); grow the shorter side until "
               "w/h = aspect_ratio; multiply both sides by padding; affine warp (bilinear, constant 0 border) "
               "of that window onto input_width x input_height")
DECODE_METHOD = ("per keypoint: argmax of the heatmap cell (u, v); DARK sub-pixel refinement (Gaussian blur of "
                 "blur_kernel, second-order Taylor step on the log-heatmap); crop pixel x = (u + 0.5) * stride - "
                 "0.5; confidence = heatmap maximum; map back to the image with the inverse crop affine")


def describe_dataset(ann_file: str | Path) -> dict:
    """What a COCO file of the project's generator says about itself: its `info`, the image
    count and the range of scene seeds (from images[].scene_seed when present)."""
    path = Path(ann_file)
    data = json.loads(path.read_text())
    info = data.get("info") or {}
    seeds = [int(im["scene_seed"]) for im in data.get("images", []) if "scene_seed" in im]
    return {
        "annotation_file": str(path),
        "info": info,
        "images": len(data.get("images", [])),
        "annotations": len(data.get("annotations", [])),
        "seed_range": [min(seeds), max(seeds)] if seeds else UNKNOWN,
    }


def generator_fields(info: dict) -> dict:
    """What a dataset's COCO `info` says of the generator that made it, for cards."""
    return {"generator": info.get("generator", UNKNOWN),
            "generator_version": info.get("generator_version", info.get("version", UNKNOWN)),
            "base_seed": info.get("seed", UNKNOWN),
            "dataset_format_version": info.get("format_version", UNKNOWN)}


def training_data(ckpt: dict, train_ann: str | Path | list | None) -> dict:
    """The card's `training_data`: generator version, seed ranges, image count, from the
    checkpoint's run config and dataset info and, when they are readable, the training split's
    annotation files (one per dataset root). Whatever none says is written as "unknown"."""
    data = dict(ckpt.get("data") or {})
    run_data = (ckpt.get("config") or {}).get("data") or {}
    files = train_ann if isinstance(train_ann, list) else [train_ann]
    parts = [describe_dataset(f) for f in files if f is not None and Path(f).is_file()]
    described = dict(parts[0]) if parts else {}
    if len(parts) > 1:
        described["seed_range"] = [p["seed_range"] for p in parts]
        described["images"] = sum(p["images"] for p in parts)
        described["annotations"] = sum(p["annotations"] for p in parts)
    return {
        **generator_fields(described.get("info", {})),
        "keypoint_schema_version": described.get("info", {}).get("keypoint_schema_version",
                                                                 ckpt.get("schema_version", UNKNOWN)),
        # A checkpoint rebuilt from a card (training.onnx_import rescue) carries the card's range.
        "seed_range": data.get("seed_range", described.get("seed_range", UNKNOWN)),
        "image_count": data.get("train_images", described.get("images", UNKNOWN)),
        "annotation_count": data.get("train_annotations", described.get("annotations", UNKNOWN)),
        "root": data.get("root", run_data.get("root", UNKNOWN)),
        "extra_roots": data.get("extra_roots", run_data.get("extra_roots", [])),
        "initialised_from": ((ckpt.get("config") or {}).get("model") or {}).get("init_from"),
        "split": run_data.get("train_split", UNKNOWN),
        "synthetic_only": True,
        "training_steps": ckpt.get("step", UNKNOWN),
        "epochs": ckpt.get("epoch", UNKNOWN),
    }


def io_fields(base: dict) -> dict:
    """The ONNX tensor names, shapes and dtypes, from the checkpoint card fields."""
    h, w, stride = base["input_height"], base["input_width"], int(base["output"]["stride"])
    k = len(base["keypoint_names"])
    return {
        "input": {"name": INPUT_NAME, "shape": [BATCH_AXIS, 3, h, w], "dtype": "float32", "layout": "NCHW"},
        "output_tensor": {"name": OUTPUT_NAME, "shape": [BATCH_AXIS, k, h // stride, w // stride],
                          "dtype": "float32"},
    }


def model_card(base: dict, precision: str, model_file: str, *, sha256: str, train_data: dict,
               metrics: dict | None, latency: dict | None, machine: dict | None, source: dict,
               export: dict, quantization: dict | None = None, notes: list[str] = ()) -> dict:
    """A full card. `base` is training.model.checkpoint_card(ckpt); `metrics` the evaluation
    metrics of this file (training.evaluate) with `split` naming the annotation file."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: {precision!r} is not one of {PRECISIONS}")
    card = dict(base)
    card["crop"] = {**base["crop"], "method": CROP_METHOD}
    card["output"] = {**base["output"], "decode_method": DECODE_METHOD}
    card.update(io_fields(base))
    card.update({
        "card_version": CARD_VERSION,
        "model_file": model_file,
        "format": "onnx",
        "precision": precision,
        "sha256": sha256,
        "training_data": train_data,
        "metrics": metrics if metrics is not None else {"oks_ap": UNKNOWN, "split": UNKNOWN},
        "latency": latency if latency is not None else UNKNOWN,
        "machine": machine if machine is not None else UNKNOWN,
        "source_checkpoint": source,
        "export": export,
    })
    if quantization is not None:
        card["quantization"] = quantization
    if notes:
        card["notes"] = list(notes)
    return card
