"""The segmentation network in the zoo: a SegNet checkpoint as ONNX FP32, FP16 and INT8, with cards.

    python -m export.segmentation --checkpoint CKPT.pt --out DIR [--config configs/export.yaml]
        [--set key=value ...] [--force]
    python -m export.zoo                    (runs this for `segmentation.checkpoint`)

The model is rebuilt from the checkpoint alone (training.segmentation.load_seg_checkpoint) and
exported with the classic TorchScript exporter, as the keypoint models are (export.onnx_export):

    input   (N, 3, H, W)  float32, normalised RGB, the whole image resized to the input size
    logits  (N, C, H, W)  float32, one channel per class of the card's `classes`; LR-ASPP
                          upsamples its stride-8 logits bilinearly to the input size

FP16 is export.quantize.to_fp16 (float32 input and output). INT8 is export.quantize.quantize_int8
(QDQ, symmetric, per-channel Conv weights) calibrated on whole training images prepared exactly as
in training; it is published only when its validation mIoU is at most
`segmentation.int8_max_miou_drop_points` below FP32's, else the cards say why (`zoo.int8`).

Every file is checked against PyTorch on validation images (largest logit difference, fraction
of pixels whose argmax class agrees) and evaluated with training.segmentation.evaluate (the
training code's confusion matrix and IoU) on the validation sets of the checkpoint's run
config, through an onnxruntime predictor. CPU latency per image is export.latency's.

Writes segmentation_<precision>.onnx + .json into the zoo folder, working in a hidden staging
folder and moving finished files in by rename; an export whose checkpoint and settings match
the cards already there is skipped (--force redoes it).
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

from export.card import CARD_VERSION, UNKNOWN, describe_dataset, generator_fields, sha256_file
from export.latency import measure_latency
from export.onnx_export import BATCH_AXIS, INPUT_NAME, OPSET, export_onnx, onnx_session
from export.quantize import quantize_int8, to_fp16
from export.gate import accuracy_drop
from export.sequence import ExportSequence
from export.zoo import (SEG_TASK, ZooError, _plain, publish_staged, resolve, shown, up_to_date,
                        write_index)
from edgemap.config import add_config_args, load_config
from edgemap.fileio import atomic_write_bytes

OUTPUT_NAME = "logits"
TASK = SEG_TASK  # the cards' `task`
EXPORTER_VERSION = "1.0"
MAX_MIOU_DROP_POINTS = 1.5
EVALUATED_WITH = ("training.segmentation.evaluate through an onnxruntime predictor: whole images resized to the "
                  "input (cv2.INTER_AREA), argmax of the logits at input resolution against the labels resized "
                  "with nearest neighbour; IoU per class from one confusion matrix over all images, mIoU over "
                  "the classes present")
INSTANCE_HOOK = "evaluate_instances"  # training.segmentation's instance box AP, used when it exists

# The settings that shape an export; everything else in the config entry (e.g. compute) does not.
DEFAULTS = {"compare_images": 8, "eval_batch_size": 8, "eval_threads": 0, "calibration_images": 32,
            "calibration_batch_size": 4, "calibration_seed": 0, "instance_images": 0, "int8_candidates": ["minmax"],
            "int8_max_miou_drop_points": MAX_MIOU_DROP_POINTS, "input_width": None, "input_height": None}


def seg_stem(precision: str) -> str:
    return f"segmentation_{precision}"


# ---------------------------------------------------------------- ONNX
def export_seg_onnx(model: torch.nn.Module, path: str | Path, input_hw: tuple[int, int], opset: int = OPSET) -> Path:
    """Write a SegNet as ONNX (input `input`, output `logits`, dynamic batch); atomic.

    export.onnx_export.export_onnx writes the graph; its exporter leaves the class and spatial
    sides of the Resize output symbolic, so they are written into the graph's output here,
    after checking that onnxruntime gives PyTorch's output shape."""
    import onnxruntime as ort

    path = Path(path)
    model = model.eval().cpu()
    example = torch.zeros(2, 3, *input_hw, dtype=torch.float32)
    with torch.no_grad():
        expected = tuple(model(example).shape)
    export_onnx(model, path, input_hw, opset, output_name=OUTPUT_NAME)
    graph = onnx.load(str(path))
    sess = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: example.numpy()})[0].shape
    if tuple(got) != expected:
        path.unlink()
        raise RuntimeError(f"{path}: onnxruntime gives logits of shape {got}, PyTorch {expected}")
    for dim, size in zip(graph.graph.output[0].type.tensor_type.shape.dim[1:], expected[1:]):
        dim.ClearField("dim_param")
        dim.dim_value = int(size)
    onnx.checker.check_model(graph, full_check=True)
    atomic_write_bytes(path, graph.SerializeToString())
    return path


def output_shape(path: str | Path) -> list:
    """The graph output's shape as [batch, C, H, W] (symbolic sides as their names)."""
    dims = onnx.load(str(path)).graph.output[0].type.tensor_type.shape.dim
    return [d.dim_param if d.dim_param else int(d.dim_value) for d in dims]


class OnnxLogits:
    """An ONNX segmentation model in the shape training.segmentation.evaluate takes as its model:
    `eval()` and a call (N, 3, H, W) float32 tensor -> (N, C, h, w) logits tensor."""

    def __init__(self, path: str | Path, threads: int = 0):
        self.path = Path(path)
        self.session = onnx_session(path, threads)

    def eval(self) -> "OnnxLogits":
        return self

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = np.ascontiguousarray(x.detach().cpu().numpy(), np.float32)
        return torch.from_numpy(self.session.run([OUTPUT_NAME], {INPUT_NAME: x})[0].astype(np.float32))


# ---------------------------------------------------------------- data
def run_config(ckpt: dict) -> dict:
    """The checkpoint's run config with its model config (what training.segmentation.build reads)."""
    cfg = json.loads(json.dumps(ckpt.get("config") or {}))
    if not (cfg.get("data") or {}).get("sets"):
        raise ValueError("segmentation checkpoint: its run config names no data.sets")
    cfg["model"] = dict(ckpt["model_config"])
    cfg.setdefault("seed", 0)
    return cfg


def split_sets(ckpt: dict, split_key: str) -> list:
    """One training.segmentation.SegDataset per data set of the run config, for `split_key`
    (train_split or val_split), without augmentation: the images exactly as training sees them."""
    from training.segmentation import SegModelConfig, make_set

    cfg = run_config(ckpt)
    mc = SegModelConfig(**ckpt["model_config"])
    classes = ckpt.get("classes")  # the labels in the model's classes (a model with static classes or not)
    return [make_set(d, split_key, mc, None, int(cfg["seed"]), classes) for d in cfg["data"]["sets"] if d.get(split_key)]


def joined(sets: list):
    from training.data import EpochConcat

    return sets[0] if len(sets) == 1 else EpochConcat(sets)


def sample_images(dataset, count: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, H, W) float32 network inputs of a seeded random subset of `dataset` (in order)."""
    n = min(int(count), len(dataset))
    picks = np.sort(rng.choice(len(dataset), size=n, replace=False))
    return np.stack([dataset[int(i)]["image"].numpy() for i in picks]).astype(np.float32)


# ---------------------------------------------------------------- checks and metrics
@torch.no_grad()
def compare_logits(model: torch.nn.Module, onnx_path: str | Path, images: np.ndarray, batch_size: int = 4) -> dict:
    """onnxruntime against PyTorch on `images` (N, 3, H, W): the largest and mean absolute logit
    difference, the largest PyTorch logit for scale, and the fraction of pixels whose argmax class
    is the same."""
    onnx_model = OnnxLogits(onnx_path)
    model.eval()
    worst, total, count, scale, agree, pixels = 0.0, 0.0, 0, 0.0, 0, 0
    for i in range(0, len(images), batch_size):
        x = torch.from_numpy(images[i:i + batch_size])
        ref, out = model(x).numpy(), onnx_model(x).numpy()
        diff = np.abs(ref - out)
        worst, total, count = max(worst, float(diff.max())), total + float(diff.sum()), count + diff.size
        scale = max(scale, float(np.abs(ref).max()))
        agree += int((ref.argmax(1) == out.argmax(1)).sum())
        pixels += ref.shape[0] * ref.shape[2] * ref.shape[3]
    return {"max_abs_diff": worst, "mean_abs_diff": total / max(count, 1), "max_abs_reference": scale,
            "argmax_agreement": agree / max(pixels, 1), "images": int(len(images))}


def evaluate_model(model, ckpt: dict, sets: list, batch_size: int = 8, instance_images: int = 0) -> dict:
    """mIoU, IoU per class and pixel accuracy of `model` (a SegNet or an OnnxLogits) on the
    validation `sets` (split_sets(ckpt, "val_split")), computed by training.segmentation.evaluate.

    When training.segmentation has `evaluate_instances` (the box AP of the instances the runtime
    makes from the labels), its result is added as `instances`: called with the predictor
    training.segmentation.torch_probabilities builds around `model` (the same preprocessing,
    the same softmax) and the run config's data.sets, on the first `instance_images` images of
    each set (0: all). pycocotools' printed tables are kept out of the export's output."""
    import training.segmentation as seg

    metrics = seg.evaluate(model, joined(sets), batch_size=batch_size)
    instances = getattr(seg, INSTANCE_HOOK, None)
    if callable(instances):
        cfg = run_config(ckpt)
        predict = seg.torch_probabilities(model, seg.SegModelConfig(**ckpt["model_config"]))
        with contextlib.redirect_stdout(io.StringIO()):
            result = instances(predict, cfg["data"]["sets"], max_images=int(instance_images), progress=False)
        metrics["instances"] = {**_plain(result), "evaluated_with": f"training.segmentation.{INSTANCE_HOOK}"}
    return metrics


def miou_gate(fp32_miou: float, int8_miou: float, max_drop_points: float = MAX_MIOU_DROP_POINTS) -> dict:
    """Pass when INT8 mIoU is at most `max_drop_points` points (mIoU x 100) below FP32."""
    drop, passed, reason = accuracy_drop(fp32_miou, int8_miou, max_drop_points, "mIoU", ("fp32_miou", "int8_miou"))
    return {"passed": passed, "fp32_miou": float(fp32_miou), "int8_miou": float(int8_miou), "drop_points": drop,
            "max_drop_points": float(max_drop_points), "reason": reason}


def int8_candidate(cand) -> dict:
    """A `segmentation.int8_candidates` entry: a calibration method name, or a dict with
    `calibrate` and optionally export.quantize's `float_ends` / `float_se` (layers kept float)."""
    cand = {"calibrate": cand} if isinstance(cand, str) else dict(cand)
    unknown = set(cand) - {"calibrate", "float_ends", "float_se"}
    if "calibrate" not in cand or unknown:
        raise ValueError(f"segmentation.int8_candidates: {cand!r} needs `calibrate` and may have only "
                         f"float_ends, float_se")
    return {"calibrate": cand["calibrate"], "float_ends": bool(cand.get("float_ends", False)),
            "float_se": bool(cand.get("float_se", False))}


def latency_per_image(path: Path, lat_cfg: dict) -> dict:
    """export.latency.measure_latency at batch 1 (one whole image)."""
    return measure_latency(path, [1], int(lat_cfg["warmup"]), int(lat_cfg["runs"]), int(lat_cfg["threads"]))


# ---------------------------------------------------------------- card parts
def describe_recordings(root: Path) -> dict:
    """Card fields of a folder of recordings: frames and sequences, the scenarios, scene seeds
    and object splits their config.yaml files name."""
    import yaml

    from edgemap import behave

    seqs = behave.find_sequences(root)
    images, cfgs = 0, []
    for q in seqs:
        s = behave.load_sequence(q)
        images += sum(1 for fp in s.frames for k in s.cameras if fp.color[k].is_file())
        path = s.root / "config.yaml"
        cfgs.append(yaml.safe_load(path.read_text()) if path.is_file() else {})
    seeds = [c["seed"] for c in cfgs if isinstance(c.get("seed"), int)]
    return {"format": "behave", "image_count": images, "sequences": len(seqs),
            "scenarios": sorted({str(c.get("scenario")) for c in cfgs if c.get("scenario")}),
            "object_splits": sorted({str((c.get("objects") or {}).get("split")) for c in cfgs if c.get("objects")}),
            "seed_range": [min(seeds), max(seeds)] if seeds else UNKNOWN, "generator": "scenegen.recording"}


def seg_training_data(ckpt: dict, compute: str | None) -> dict:
    """The card's `training_data`: per data set of the run config its root, class, split and what
    its annotation file says of itself (export.card.describe_dataset: generator, image count,
    scene seed range); totals over the sets."""
    from training.segmentation import resolve as data_path

    cfg = ckpt.get("config") or {}
    sets = []
    for d in (cfg.get("data") or {}).get("sets") or []:
        split = d.get("train_split", "train")
        if not split:  # a validation-only set (train_split: null) did not train the model
            continue
        ann = data_path(d["root"]) / "annotations" / f"{split}.json"
        entry = {"root": str(d["root"]), "cls": d.get("cls"), "split": split}
        if d.get("format") == "behave":
            entry.update(describe_recordings(data_path(d["root"])))
        elif ann.is_file():
            desc = describe_dataset(ann)
            entry.update({"image_count": desc["images"], "annotation_count": desc["annotations"],
                          "seed_range": desc["seed_range"], **generator_fields(desc["info"])})
        else:
            entry.update({"image_count": UNKNOWN, "seed_range": UNKNOWN, "note": f"{ann} not readable here"})
        sets.append(entry)
    counts = [s["image_count"] for s in sets]
    return {"sets": sets,
            "image_count": sum(counts) if counts and all(isinstance(c, int) for c in counts) else UNKNOWN,
            "roots": [s["root"] for s in sets],
            "seed_range": [s["seed_range"] for s in sets],
            "generator_version": sorted({str(s.get("generator_version", UNKNOWN)) for s in sets}) or UNKNOWN,
            "labels": "generator instance masks (ids 1..999 the set's class, 1000..1999 person), else COCO "
                      "segmentations; recordings (format behave): instance masks with objects_gt.json's classes, "
                      "person masks",
            "initialised_from": (cfg.get("model") or {}).get("init_from"),
            "synthetic_only": True, "training_steps": ckpt.get("step", UNKNOWN), "epochs": ckpt.get("epoch", UNKNOWN),
            "seed": cfg.get("seed", UNKNOWN), "compute": compute or UNKNOWN}


def resolution_note(input_hw: tuple[int, int], out_shape: list) -> str:
    """How the output's spatial size relates to the input, as measured on the exported graph."""
    h, w = input_hw
    oh, ow = out_shape[2], out_shape[3]
    if (oh, ow) == (h, w):
        return "input/1 (LR-ASPP upsamples to the input)"
    if isinstance(oh, int) and oh and h % oh == 0 and w % ow == 0 and h // oh == w // ow:
        return f"input/{h // oh}"
    return f"{ow}x{oh} (WxH) for a {w}x{h} input"


# ---------------------------------------------------------------- the export
class SegExport(ExportSequence):
    """The segmentation model through the export sequence (export.sequence): exported, checked,
    evaluated and measured in a staging folder, then published into the zoo folder `out`."""

    def __init__(self, entry: dict, cfg: dict, out: Path):
        from training.segmentation import load_seg_checkpoint

        self.entry = {**DEFAULTS, **{k: v for k, v in entry.items() if v is not None}}
        self.cfg, self.out = cfg, Path(out)
        self.ckpt_path = resolve(entry["checkpoint"])
        self.model, self.ckpt = load_seg_checkpoint(self.ckpt_path)
        mc = self.ckpt["model_config"]
        # The network is fully convolutional: it may be exported for a larger input than it was
        # trained at (small far objects keep more pixels). Everything downstream (the ONNX
        # graph, the validation images, the card) reads model_config, so the override is set there.
        for key in ("input_width", "input_height"):
            if self.entry.get(key):
                mc[key] = int(self.entry[key])
        self.input_hw = (int(mc["input_height"]), int(mc["input_width"]))
        self.classes = list(self.ckpt.get("classes") or [])
        if len(self.classes) != int(mc["num_classes"]):
            raise ValueError(f"{self.ckpt_path}: {len(self.classes)} classes for a {mc['num_classes']}-class model")
        self.val = split_sets(self.ckpt, "val_split")
        self.ckpt_sha = sha256_file(self.ckpt_path)
        self.digest = self.settings_digest()
        self.stage = self.out / ".staging-segmentation"
        self.train_data = seg_training_data(self.ckpt, self.entry.get("compute"))

    def settings_digest(self) -> str:
        shaping = {k: self.entry[k] for k in DEFAULTS}
        relevant = {"exporter": EXPORTER_VERSION, "task": TASK, "settings": shaping,
                    "opset": self.cfg.get("opset", OPSET), "latency": self.cfg["latency"],
                    "val": [str(s.ann_file) for s in self.val]}
        return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()

    def source(self) -> dict:
        return {"path": str(self.entry["checkpoint"]), "sha256": self.ckpt_sha, "step": self.ckpt.get("step"),
                "epoch": self.ckpt.get("epoch"), "model_config": self.ckpt["model_config"],
                "training_metrics": _plain(self.ckpt.get("metrics") or {})}

    def export_info(self, extra: dict | None = None) -> dict:
        info = {"exporter": f"export.segmentation {EXPORTER_VERSION}", "torch_onnx": "classic exporter (dynamo=False)",
                "opset": int(self.cfg.get("opset", OPSET)), "dynamic_axes": {INPUT_NAME: [0], OUTPUT_NAME: [0]},
                "settings_sha256": self.digest}
        return {**info, **(extra or {})}

    def card(self, precision: str, path: Path, out_shape: list, metrics=None, latency=None, machine=None,
             quantization=None, extra_export=None, notes=(), zoo=None) -> dict:
        h, w = self.input_hw
        pre = self.ckpt.get("preprocess") or {}
        card = {
            "card_version": CARD_VERSION, "task": TASK, "model_file": path.name, "format": "onnx",
            "precision": precision, "sha256": sha256_file(path),
            "classes": self.classes, "input_width": w, "input_height": h,
            "color_order": pre.get("color_order", "RGB"), "mean": list(pre.get("mean", [])),
            "std": list(pre.get("std", [])),
            "resize": {"method": pre.get("resize", "whole image to input size (cv2.INTER_AREA)"),
                       "interpolation": "area (cv2.INTER_AREA), as training", "keep_aspect_ratio": False,
                       "normalise": "RGB / 255, then (x - mean) / std per channel"},
            "input": {"name": INPUT_NAME, "shape": [BATCH_AXIS, 3, h, w], "dtype": "float32", "layout": "NCHW"},
            "output": {"name": OUTPUT_NAME, "layout": "NCHW", "shape": out_shape, "dtype": "float32",
                       "resolution": resolution_note(self.input_hw, out_shape),
                       "decode": "class index = argmax over C (index into classes); at the image's own size: "
                                 "softmax over C, resize the probabilities bilinearly to the image, argmax "
                                 "(runtime.edge.segmentation.OnnxSegmenter, training.segmentation.torch_probabilities)"},
            "training_data": self.train_data,
            "compute": self.train_data["compute"],
            "metrics": metrics if metrics is not None else {"mIoU": UNKNOWN, "split": UNKNOWN},
            "latency": latency if latency is not None else UNKNOWN,
            "machine": machine if machine is not None else UNKNOWN,
            "source_checkpoint": self.source(),
            "export": self.export_info(extra_export),
        }
        if metrics is not None:
            card["metrics"]["split"] = [shown(s.ann_file) for s in self.val]
        if quantization is not None:
            card["quantization"] = quantization
        if notes:
            card["notes"] = list(notes)
        if zoo is not None:
            card["zoo"] = zoo
        return card

    # ------------------------------------------------------------ the export sequence's hooks (export.sequence)
    label = "zoo segmentation"
    score_key, score_name = "mIoU", "mIoU"

    def int8_candidates(self) -> list:
        return list(self.entry["int8_candidates"] or [])

    def int8_path(self) -> Path:
        return self.stage / f"{seg_stem('int8')}.onnx"

    def export_float(self, step) -> tuple[dict, dict]:
        e = self.entry
        # One generator for the comparison images and then the calibration images (prepare_int8).
        self._rng = np.random.default_rng(int(e["calibration_seed"]))
        self._val_images = sample_images(joined(self.val), int(e["compare_images"]), self._rng)
        files = {"fp32": self.stage / f"{seg_stem('fp32')}.onnx", "fp16": self.stage / f"{seg_stem('fp16')}.onnx"}
        export_seg_onnx(self.model, files["fp32"], self.input_hw, int(self.cfg.get("opset", OPSET)))
        to_fp16(files["fp32"], files["fp16"])
        self._out_shape = output_shape(files["fp32"])
        checks = {p: compare_logits(self.model, f, self._val_images) for p, f in files.items()}
        step("exported fp32, fp16")
        return files, checks

    def _evaluate(self, path: Path) -> dict:
        e = self.entry
        return evaluate_model(OnnxLogits(path, int(e["eval_threads"])), self.ckpt, self.val, int(e["eval_batch_size"]),
                              int(e["instance_images"]))

    def evaluate_float(self, files: dict, step) -> dict:
        metrics = {p: self._evaluate(f) for p, f in files.items()}
        step(f"evaluated fp32, fp16: mIoU {metrics['fp32']['mIoU']:.4f}")
        return metrics

    def prepare_int8(self, files: dict, candidates: list) -> None:
        self._fp32 = files["fp32"]
        if candidates:
            self._calib_sets = split_sets(self.ckpt, "train_split")
            self._calib = sample_images(joined(self._calib_sets), int(self.entry["calibration_images"]), self._rng)

    def quantize_candidate(self, i: int, cand, path: Path, step) -> tuple[dict, object]:
        cand = int8_candidate(cand)
        quantize_int8(self._fp32, path, self._calib, cand["calibrate"], "per_tensor",
                      int(self.entry["calibration_batch_size"]), float_ends=cand["float_ends"], float_se=cand["float_se"])
        quant = {**cand, "calibration_images": int(len(self._calib)),
                 "calibration_split": [shown(s.ann_file) for s in self._calib_sets]}
        return quant, self.model

    def evaluate_candidate(self, path: Path, quant: dict) -> dict:
        return self._evaluate(path)

    def gate(self, fp32: dict, int8: dict) -> dict:
        return miou_gate(fp32["mIoU"], int8["mIoU"], float(self.entry["int8_max_miou_drop_points"]))

    def compare(self, reference, path: Path) -> dict:
        return compare_logits(reference, path, self._val_images)

    def candidate_summary(self, t: dict) -> dict:
        return {**t["candidate"], "mIoU": t["metrics"]["mIoU"], "gate": t["gate"],
                "argmax_agreement": t["check"]["argmax_agreement"]}

    def refusal(self, reason: str) -> str:
        return f"segmentation: INT8 REFUSED - {reason}. The zoo gets no INT8 segmentation model."

    def latency(self, path: Path) -> dict:
        return latency_per_image(path, self.cfg["latency"])

    def final_card(self, precision: str, path: Path, *, metrics: dict, check: dict, latency: dict, machine: dict,
                   quantization: dict | None, extra_export: dict, notes: list, zoo: dict) -> dict:
        m = metrics
        card_m = {"mIoU": m["mIoU"], "IoU": m["IoU"], "pixel_accuracy": m["pixel_accuracy"],
                  "images": len(joined(self.val)), "evaluated_with": EVALUATED_WITH, "vs_pytorch": check}
        if "instances" in m:
            card_m["instances"] = m["instances"]
        return self.card(precision, path, self._out_shape, metrics=card_m, latency=latency, machine=machine,
                         quantization=quantization, extra_export=extra_export, notes=notes, zoo=zoo)

    def report(self, published: list, metrics: dict, checks: dict, latency: dict, machine: dict,
               int8_status: dict) -> dict:
        val_count = len(joined(self.val))
        for p in published:
            c, lat = checks[p], latency[p]["batch_1"]["median_ms"]
            ious = ", ".join(f"{k} {'-' if v is None else f'{v:.3f}'}" for k, v in metrics[p]["IoU"].items())
            print(f"segmentation {p}: mIoU {metrics[p]['mIoU']:.4f} ({ious}; pixel accuracy "
                  f"{metrics[p]['pixel_accuracy']:.4f}, {val_count} val images), max |diff| vs PyTorch "
                  f"{c['max_abs_diff']:.3g} (logits up to {c['max_abs_reference']:.3g}), argmax agreement "
                  f"{c['argmax_agreement']:.5f}, {lat:.1f} ms / image on {machine['cpu']}")
            inst = metrics[p].get("instances")
            if inst:
                boxes = ", ".join(f"{k} {v['box_AP']:.4f}" for k, v in inst.items() if isinstance(v, dict)
                                  and "box_AP" in v)
                print(f"segmentation {p}: instance box AP {boxes} ({inst.get('images')} images)")
        if not int8_status["published"]:
            print(f"segmentation int8: not published ({int8_status['reason']})")
        return {"published": published, "metrics": metrics, "checks": checks, "latency": latency,
                "int8": int8_status}

    def publish(self, files: dict) -> None:
        publish_staged(files, self.out, seg_stem("int8"), self.stage)


def export_segmentation(cfg: dict, out: Path, force: bool = False, progress: bool = True) -> dict:
    """The `segmentation` entry of an export config into the zoo folder `out` (skipped when its
    checkpoint and settings match the cards there, unless `force`)."""
    job = SegExport(cfg["segmentation"], cfg, out)
    if not force and up_to_date(out, "segmentation", job.ckpt_sha, job.digest, stem=lambda _, p: seg_stem(p)):
        print(f"segmentation: up to date in {out} (checkpoint and settings unchanged); --force to redo")
        return {"skipped": True}
    out.mkdir(parents=True, exist_ok=True)
    return job.run(progress)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p, "export.yaml")
    p.add_argument("--checkpoint", default=None, help="segmentation checkpoint (default: segmentation.checkpoint)")
    p.add_argument("--out", default=None, help="zoo folder to write (default: the config's out)")
    p.add_argument("--force", action="store_true", help="re-export when up to date")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-index", action="store_true", help="do not rewrite README.md, SHA256SUMS, build_engines.sh")
    return p


def main(args) -> dict:
    cfg = load_config(args.config, args.overrides)
    cfg["segmentation"] = dict(cfg.get("segmentation") or {})
    if args.checkpoint:
        cfg["segmentation"]["checkpoint"] = args.checkpoint
    if args.out:
        cfg["out"] = args.out
    path = cfg["segmentation"].get("checkpoint")
    if not path or not resolve(path).is_file():
        raise ZooError(f"segmentation.checkpoint: {resolve(path) if path else 'not set'} not found "
                       f"(train it with `make segment`, or pass --checkpoint)")
    out = resolve(cfg["out"])
    result = export_segmentation(cfg, out, args.force, not args.no_progress)
    if not args.no_index:
        write_index(out, cfg)
    return result


def cli(argv=None) -> None:
    try:
        main(get_args_parser().parse_args(argv))
    except ZooError as e:
        raise SystemExit(f"export.segmentation: {e}") from None


if __name__ == "__main__":
    cli(sys.argv[1:])
