"""The model zoo: every trained keypoint checkpoint as ONNX FP32, FP16 and INT8, with cards.

    python -m export.zoo [--config configs/export.yaml] [--set key=value ...] [--force]
    python -m export.zoo --add-turn CLASS --set classes.CLASS.turn_checkpoint=RUN/last.pt   (export.turns)
    python -m export.zoo --clean-graphs | --remeasure-latency   (a published zoo's files, in place)
    make export-jetson

For each class in the config: rebuild the model from its checkpoint, export FP32 ONNX and
check it against PyTorch on validation crops, convert to FP16, quantize INT8 (QDQ) with each
configured calibration candidate, evaluate every file with training.evaluate on the
validation split, gate INT8 (at most int8.max_ap_drop_points below FP32, else it is not
published and the cards say why), measure CPU latency, and write to the zoo folder:

    keypoints_<class>_<precision>.onnx + .json (model card, docs/formats/model_cards.md)
    segmentation_<precision>.onnx + .json when `segmentation.checkpoint` is set (export.segmentation)
    SHA256SUMS, README.md (table of models), build_engines.sh (TensorRT engines on the Jetson),
    export_config.yaml (the config that made it)

Work happens in a hidden staging folder inside the zoo and files are moved in by rename, so
the zoo never holds half a model. A class whose checkpoint and settings have not changed
since its cards were written is skipped, so re-running is idempotent; --force redoes it.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from export.card import model_card, sha256_file, training_data
from export.engines import build_engines_script
from export.gate import gate_both, int8_gate
from export.latency import machine_description, measure_latency
from export.onnx_export import OPSET, compare, export_onnx
from export.provenance import publish_provenance
from export.quantize import dataset_crops, inspect_qdq, quantize_int8, to_fp16
from export.sequence import FLOAT_BIASES, ExportSequence
from edgemap.config import REPO_ROOT, add_config_args, load_config, save_config
from edgemap.fileio import atomic_write_text
from edgemap.model_card import SEG_TASK, TURN_TASK, card_path, check_card, read_card, write_card, zoo_cards

EXPORTER_VERSION = "1.0"
EVALUATED_WITH = ("training.evaluate: top-down on ground-truth boxes, no flip test, pycocotools OKS AP; "
                  "flip_test: the same with the mirrored crop's heatmaps averaged in (training.evaluate "
                  "--flip-test; the runtime's edge.keypoint_flip_test)")
FLIP_KEYS = ("AP", "AP50", "AP75", "AR", "mean_px_error", "upright")
TURNS_NOTE = ("; each crop turned first by the quarter turn the class's turn model gives its box (metrics.turns; "
              "training.evaluate --turns TURN_MODEL.onnx); without_turn_model: the same file on unturned crops")


def turn_stem(cls: str) -> str:
    return f"turn_{cls}_fp32"


class ZooError(RuntimeError):
    pass


def resolve(path: str | Path) -> Path:
    path = Path(path)
    return path if path.is_absolute() else REPO_ROOT / path


def shown(path: str | Path) -> str:
    """A path as cards print it: relative to the repository when inside it."""
    path = Path(path)
    try:
        return str(path.resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def make_readable(path: Path) -> None:
    """Published files are world-readable (temporary files are created owner-only)."""
    path.chmod(0o755 if path.suffix == ".sh" else 0o644)


def model_stem(cls: str, precision: str) -> str:
    return f"keypoints_{cls}_{precision}"


# ---------------------------------------------------------------- inputs
def data_paths(cls: str, entry: dict, ckpt: dict, calib_split: str) -> dict:
    """Validation and calibration annotation files and image folders for a class: from the
    config entry, else from the checkpoint's run config. Checked to exist."""
    run = (ckpt.get("config") or {}).get("data") or {}
    root = resolve(run["root"]) if run.get("root") else None
    # Validation from the run's data.val_root when it had one (training.train does the same).
    val_root = resolve(run["val_root"]) if run.get("val_root") else root

    def pick(key: str, split: str | None, sub: str, base: Path | None) -> Path:
        if entry.get(key):
            return resolve(entry[key])
        if base is None or not split:
            raise ZooError(f"classes.{cls}.{key}: not set and the checkpoint's run config has no data.root")
        return base / sub / (f"{split}.json" if sub == "annotations" else split)

    paths = {"val_ann": pick("val_ann", run.get("val_split", "val"), "annotations", val_root),
             "val_images": pick("val_images", run.get("val_split", "val"), "images", val_root),
             "calib_ann": pick("calib_ann", calib_split, "annotations", root),
             "calib_images": pick("calib_images", calib_split, "images", root)}
    for key, path in paths.items():
        if not path.exists():
            raise ZooError(f"classes.{cls}.{key}: {path} not found")
    return paths


def train_annotations(ckpt: dict) -> list[Path]:
    """The training split's annotation files named by the checkpoint's run config (data.root
    and data.extra_roots)."""
    run = (ckpt.get("config") or {}).get("data") or {}
    roots = ([run["root"]] if run.get("root") else []) + list(run.get("extra_roots") or [])
    return [resolve(r) / "annotations" / f"{run.get('train_split', 'train')}.json" for r in roots]


def settings_digest(cls: str, entry: dict, cfg: dict, paths: dict) -> str:
    """A hash of everything that shapes a class's exports, so an unchanged class can be skipped."""
    relevant = {"exporter": EXPORTER_VERSION, "class": cls, "entry": entry, "opset": cfg.get("opset", OPSET),
                "calibration": cfg["calibration"], "int8": cfg["int8"], "evaluation": cfg["evaluation"],
                "latency": cfg["latency"], "paths": {k: str(v) for k, v in paths.items()}}
    return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()


def up_to_date(out: Path, cls: str, ckpt_sha: str, digest: str, stem=model_stem) -> bool:
    """True when the zoo holds this class's cards for this checkpoint and these settings, and
    every model file matches the checksum in its card. `stem(cls, precision)` names the files
    (the segmentation model passes its own)."""
    fp32_card = out / f"{stem(cls, 'fp32')}.json"
    if not fp32_card.is_file():
        return False
    published = read_card(fp32_card).get("zoo", {}).get("published", [])
    for precision in published or ["fp32"]:
        card_json = out / f"{stem(cls, precision)}.json"
        onnx_path = card_json.with_suffix(".onnx")
        if not (card_json.is_file() and onnx_path.is_file()):
            return False
        card = read_card(card_json)
        source = card.get("source_checkpoint", {})
        # An INT8 model from the QAT copy names that copy and, as fine_tuned_from, this checkpoint
        # (the copy's own checksum is in the settings digest).
        if ((source.get("fine_tuned_from") or source).get("sha256") != ckpt_sha
                or card.get("export", {}).get("settings_sha256") != digest
                or card.get("sha256") != sha256_file(onnx_path)):
            return False
    return True


# ---------------------------------------------------------------- evaluation
def evaluate_model(model_path: str | Path, ann: str | Path, images: str | Path, batch_size: int = 16,
                   threads: int = 0, flip_test: bool = False, turns: np.ndarray | None = None) -> dict:
    """OKS AP and pixel metrics of a model file (.pt, or .onnx with its card beside) on a COCO
    keypoints file, exactly as `python -m training.evaluate` computes them (same predictor,
    same dataset crops, same pycocotools evaluation), without writing result files.

    flip_test: also evaluate with the flip test, into metrics["flip_test"] (FLIP_KEYS).
    turns: (N,) quarter turns per annotation to crop with (a turn model's, `val_turns`)."""
    from training.data import TopDownDataset
    from training.evaluate import evaluate, load_predictor

    predictor = load_predictor(model_path, threads)
    card = predictor.card
    dataset = TopDownDataset(ann, images, card["class"], predictor.crop, predictor.codec, augment=None,
                             min_keypoints=0, mean=card["mean"], std=card["std"])
    if turns is not None:
        dataset.turns = np.asarray(turns, int)
    metrics, _, _ = evaluate(predictor, dataset, flip_test=False, batch_size=batch_size, workers=0, progress=False)
    if flip_test:
        flipped, _, _ = evaluate(predictor, dataset, flip_test=True, batch_size=batch_size, workers=0, progress=False)
        metrics["flip_test"] = {k: flipped[k] for k in FLIP_KEYS if k in flipped}
    return metrics


def card_metrics(metrics: dict, paths: dict, check: dict, turns: dict | None = None) -> dict:
    out = {**_scores(metrics), "pck@0.05": metrics["PCK@0.05"], "annotations": metrics["annotations"],
           "split": shown(paths["val_ann"]), "images": shown(paths["val_images"]),
           "evaluated_with": EVALUATED_WITH + (TURNS_NOTE if turns else ""), "vs_pytorch": check}
    if metrics.get("flip_test"):
        out["flip_test"] = _scores(metrics["flip_test"])
    if turns:
        out["turns"] = turns
    return out


def _scores(m: dict) -> dict:
    """Card form of training.evaluate's OKS figures, with the upright-only ones where measured."""
    out = {"oks_ap": m["AP"], "ap50": m["AP50"], "ap75": m["AP75"], "ar": m["AR"], "mean_px_error": m["mean_px_error"]}
    if m.get("upright"):
        out["upright"] = _upright(m["upright"])
    return out


def _upright(u: dict) -> dict:
    """Card form of training.evaluate's upright-only metrics."""
    return {"oks_ap": u.get("AP"), "ap50": u.get("AP50"), "mean_px_error": u.get("mean_px_error"),
            "annotations": u["annotations"], "of": u["of"], "max_tilt_deg": u.get("max_tilt_deg")}


# ---------------------------------------------------------------- one class
class ClassExport(ExportSequence):
    """One keypoint class through the export sequence (export.sequence): exported, gated and
    measured in a staging folder, then published."""

    def __init__(self, cls: str, entry: dict, cfg: dict, out: Path):
        from training.model import checkpoint_card, load_checkpoint_model

        self.cls, self.entry, self.cfg, self.out = cls, entry, cfg, out
        self.ckpt_path = resolve(entry["checkpoint"])
        self.model, self.ckpt = load_checkpoint_model(self.ckpt_path)
        if self.ckpt.get("class") != cls:
            raise ZooError(f"{self.ckpt_path}: field 'class' is {self.ckpt.get('class')!r}, config entry is {cls!r}")
        self.base = checkpoint_card(self.ckpt)
        self.paths = data_paths(cls, entry, self.ckpt, cfg["calibration"]["split"])
        self.ckpt_sha = sha256_file(self.ckpt_path)
        self.qat = self._load_qat(entry.get("qat_checkpoint"))
        qat_sha = self.qat["sha256"] if self.qat else None
        from export.turns import checked_turn_checkpoint

        self.turn_ckpt = checked_turn_checkpoint(cls, entry)
        turn_sha = sha256_file(self.turn_ckpt) if self.turn_ckpt else None
        self.digest = settings_digest(cls, {**entry, "qat_checkpoint_sha256": qat_sha, "turn_checkpoint_sha256": turn_sha},
                                      cfg, self.paths)
        self.stage = out / f".staging-{cls}"
        self.turn = None  # the class's turn model (export.turns.TurnExport), exported in evaluate_float
        self.turns: np.ndarray | None = None  # its turns for the validation annotations
        self._calibration_sets: dict[int, np.ndarray] = {}  # calibration_count -> crops (_calibration_crops)
        self.train_data = training_data(self.ckpt, train_annotations(self.ckpt))
        # What the checkpoint cannot know about itself: the machine and time that trained it.
        self.train_data["compute"] = entry.get("compute") or "unknown"

    def _load_qat(self, path) -> dict | None:
        """The quantization-aware fine-tuned checkpoint (training.qat) that INT8 candidates with
        `from: qat` quantize; it must be this class's model with the same layout."""
        if not path:
            return None
        from training.model import load_checkpoint_model

        ckpt_path = resolve(path)
        if not ckpt_path.is_file():
            # Not an error: QAT is an optional second run (`make qat`); its candidates are skipped.
            print(f"{self.cls}: classes.{self.cls}.qat_checkpoint {ckpt_path} not found; INT8 candidates "
                  "with from: qat are skipped")
            return None
        model, ckpt = load_checkpoint_model(ckpt_path)
        if ckpt.get("class") != self.cls or ckpt["model_config"] != self.ckpt["model_config"]:
            raise ZooError(f"{ckpt_path}: field 'model_config' or 'class' differs from classes.{self.cls}.checkpoint's; "
                           "fine-tune the same model (configs/train_qat.yaml, model.init_from)")
        if not (ckpt.get("qat") or {}).get("enabled"):
            raise ZooError(f"{ckpt_path}: field 'qat.enabled' is not true; not a quantization-aware run")
        return {"model": model, "ckpt": ckpt, "path": str(path), "sha256": sha256_file(ckpt_path),
                "compute": self.entry.get("qat_compute") or "unknown"}

    def export_turn_model(self, step) -> None:
        """The class's turn model into the staging folder by the turn kind's own export step
        (export.turns.TurnExport), its turns kept for evaluating this class's files."""
        from export.turns import TurnExport

        self.turn = TurnExport(self.cls, self.entry, self.cfg, self.out, self.turn_ckpt, self.paths, self.stage)
        self.turn.export_float(lambda what, n=1: step(f"turn model: {what}", 0))
        self.turns = self.turn.turns

    def source(self, which: str = "checkpoint") -> dict:
        if which == "qat":
            ck = self.qat["ckpt"]
            return {"path": self.qat["path"], "sha256": self.qat["sha256"], "step": ck.get("step"),
                    "epoch": ck.get("epoch"), "model_config": ck["model_config"],
                    "training_metrics": _plain(ck.get("metrics") or {}),
                    "fine_tuned_from": {"path": str(self.entry["checkpoint"]), "sha256": self.ckpt_sha},
                    "quantization_aware": {**ck["qat"], "compute": self.qat["compute"]}}
        return {"path": str(self.entry["checkpoint"]), "sha256": self.ckpt_sha, "step": self.ckpt.get("step"),
                "epoch": self.ckpt.get("epoch"), "model_config": self.ckpt["model_config"],
                "training_metrics": _plain(self.ckpt.get("metrics") or {})}

    def export_info(self, extra: dict | None = None) -> dict:
        info = {"exporter": f"export.zoo {EXPORTER_VERSION}", "torch_onnx": "classic exporter (dynamo=False)",
                "opset": int(self.cfg.get("opset", OPSET)), "dynamic_axes": {"input": [0], "heatmaps": [0]},
                "settings_sha256": self.digest}
        return {**info, **(extra or {})}

    def card(self, precision: str, path: Path, metrics=None, latency=None, machine=None, quantization=None,
             extra_export=None, notes=(), zoo=None) -> dict:
        which = (quantization or {}).get("from", "checkpoint")
        card = model_card(self.base, precision, path.name, sha256=sha256_file(path), train_data=self.train_data,
                          metrics=metrics, latency=latency, machine=machine, source=self.source(which),
                          export=self.export_info(extra_export), quantization=quantization, notes=notes)
        if zoo is not None:
            card["zoo"] = zoo
        return card

    def evaluate(self, precision: str, path: Path, **card_kw) -> dict:
        """Write a provisional card beside `path` (training.evaluate reads it), then evaluate."""
        write_card(card_path(path), self.card(precision, path, **card_kw))
        ev = self.cfg["evaluation"]
        return evaluate_model(path, self.paths["val_ann"], self.paths["val_images"], int(ev["batch_size"]),
                              int(ev["threads"]), bool(ev.get("flip_test", True)), self.turns)

    def _calibration_crops(self, i: int, cand: dict, default: np.ndarray) -> np.ndarray:
        """The crops candidate i calibrates on: `default` (calibration.count crops, also for a
        calibration_count equal to it), or with another `calibration_count: N` its own N crops,
        drawn by a generator of their own seeded with calibration.seed (a fixed draw per count,
        whatever the candidates before it drew; several candidates with the same count share
        one draw)."""
        count = cand.get("calibration_count")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ZooError(f"int8.candidates[{i}].calibration_count: must be a positive integer, got {count!r}")
        if count is None or count == int(self.cfg["calibration"]["count"]):
            return default
        if count not in self._calibration_sets:
            self._calibration_sets[count] = dataset_crops(
                self.paths["calib_ann"], self.paths["calib_images"], self.base, count,
                np.random.default_rng(int(self.cfg["calibration"]["seed"])))
        return self._calibration_sets[count]

    # ------------------------------------------------------------ the export sequence's hooks (export.sequence)
    label = property(lambda self: f"zoo {self.cls}")
    score_key, score_name = "AP", "AP"

    def int8_candidates(self) -> list:
        return list(self.cfg["int8"]["candidates"])

    def int8_path(self) -> Path:
        return self.stage / f"{model_stem(self.cls, 'int8')}.onnx"

    def export_float(self, step) -> tuple[dict, dict]:
        cfg, cls = self.cfg, self.cls
        h, w = self.base["input_height"], self.base["input_width"]
        # One generator for the validation crops and then the calibration crops (prepare_int8).
        self._rng = np.random.default_rng(int(cfg["calibration"]["seed"]))
        self._val_crops = dataset_crops(self.paths["val_ann"], self.paths["val_images"], self.base,
                                        int(cfg["evaluation"]["compare_crops"]), self._rng)
        files = {"fp32": self.stage / f"{model_stem(cls, 'fp32')}.onnx",
                 "fp16": self.stage / f"{model_stem(cls, 'fp16')}.onnx"}
        export_onnx(self.model, files["fp32"], (h, w), int(cfg.get("opset", OPSET)))
        checks = {"fp32": compare(self.model, files["fp32"], self._val_crops)}
        to_fp16(files["fp32"], files["fp16"])
        checks["fp16"] = compare(self.model, files["fp16"], self._val_crops)
        step("exported fp32, fp16")
        return files, checks

    def evaluate_float(self, files: dict, step) -> dict:
        if self.turn_ckpt:
            self.export_turn_model(step)
        metrics = {p: self.evaluate(p, files[p]) for p in ("fp32", "fp16")}
        step("evaluated fp32, fp16")
        return metrics

    def prepare_int8(self, files: dict, candidates: list) -> None:
        cfg = self.cfg
        self._calib = dataset_crops(self.paths["calib_ann"], self.paths["calib_images"], self.base,
                                    int(cfg["calibration"]["count"]), self._rng)
        # INT8 candidates quantize the published FP32 model, or (`from: qat`) the FP32 export of
        # the quantization-aware fine-tuned checkpoint; either way the gate compares with the
        # published FP32 model's AP.
        self._sources = {"checkpoint": (self.model, files["fp32"])}
        if self.qat is not None:
            qat_fp32 = self.stage / "qat_fp32.onnx"
            h, w = self.base["input_height"], self.base["input_width"]
            export_onnx(self.qat["model"], qat_fp32, (h, w), int(cfg.get("opset", OPSET)))
            self._sources["qat"] = (self.qat["model"], qat_fp32)

    def quantize_candidate(self, i: int, cand: dict, path: Path, step) -> tuple[dict, object] | None:
        origin = cand.get("from", "checkpoint")
        if origin not in ("checkpoint", "qat"):
            raise ZooError(f"int8.candidates[{i}].from: {origin!r} is not checkpoint or qat")
        if origin not in self._sources:
            print(f"{self.cls}: int8 candidate {i} needs classes.{self.cls}.qat_checkpoint; skipped")
            step(f"skipped int8 candidate {i}", 2)  # its quantize and evaluate steps
            return None
        source_model, source_onnx = self._sources[origin]
        crops = self._calibration_crops(i, cand, self._calib)
        quantize_int8(source_onnx, path, crops, cand["calibrate"], cand["deconv"],
                      int(self.cfg["calibration"]["batch_size"]), float_ends=bool(cand.get("float_ends", False)),
                      float_se=bool(cand.get("float_se", False)),
                      float_conv_outputs=bool(cand.get("float_conv_outputs", False)),
                      conv_only=bool(cand.get("conv_only", False)),
                      float_nodes=list(cand.get("float_nodes") or []))
        quant = {**cand, "from": origin, "calibration_crops": int(len(crops)),
                 "calibration_split": shown(self.paths["calib_ann"])}
        return quant, source_model

    def candidate_label(self, quant: dict) -> str:
        return f"{quant['calibrate']}/{quant['deconv']}"

    def evaluate_candidate(self, path: Path, quant: dict) -> dict:
        return self.evaluate("int8", path, quantization=quant)

    def gate(self, fp32: dict, int8: dict):
        limit = float(self.cfg["int8"]["max_ap_drop_points"])
        gate = int8_gate(fp32["AP"], int8["AP"], limit)
        if "flip_test" in int8:
            # The runtime may run with the flip test, so INT8 must keep within the limit there too.
            gate = gate_both(gate, int8_gate(fp32["flip_test"]["AP"], int8["flip_test"]["AP"], limit))
        return gate

    def compare(self, reference, path: Path) -> dict:
        return compare(reference, path, self._val_crops)

    def candidate_summary(self, t: dict) -> dict:
        return {**t["candidate"], "oks_ap": t["metrics"]["AP"],
                **({"oks_ap_flip_test": t["metrics"]["flip_test"]["AP"]} if "flip_test" in t["metrics"] else {}),
                "gate": t["gate"].to_dict(),
                "conv_transpose_weights": t["qdq"]["weights"].get("ConvTranspose", {})}

    def refusal(self, reason: str) -> str:
        return f"{self.cls}: INT8 REFUSED - {reason}. The zoo gets no INT8 model for {self.cls}."

    def install_int8(self, best: dict, path: Path) -> None:
        os.replace(best["file"], path)
        os.replace(card_path(best["file"]), card_path(path))  # its provisional card

    def latency(self, path: Path) -> dict:
        lat = self.cfg["latency"]
        return measure_latency(path, lat["batch_sizes"], int(lat["warmup"]), int(lat["runs"]), int(lat["threads"]))

    def after_latency(self, files: dict, metrics: dict, machine: dict) -> None:
        if self.turn is None:
            return
        # What the turn model adds: the same files on unturned crops.
        ev = self.cfg["evaluation"]
        for p, f in files.items():
            metrics[p]["without_turn_model"] = evaluate_model(f, self.paths["val_ann"], self.paths["val_images"],
                                                              int(ev["batch_size"]), int(ev["threads"]),
                                                              bool(ev.get("flip_test", True)))
        self.turn.finish_card(machine)

    def final_card(self, precision: str, path: Path, *, metrics: dict, check: dict, latency: dict, machine: dict,
                   quantization: dict | None, extra_export: dict, notes: list, zoo: dict) -> dict:
        card_m = card_metrics(metrics, self.paths, check, self.turn.turns_info() if self.turn else None)
        if "without_turn_model" in metrics:
            plain = metrics["without_turn_model"]
            card_m["without_turn_model"] = {**_scores(plain), **(
                {"flip_test": _scores(plain["flip_test"])} if "flip_test" in plain else {})}
        card = self.card(precision, path, metrics=card_m, latency=latency, machine=machine,
                         quantization=quantization, extra_export=extra_export, notes=notes, zoo=zoo)
        return check_card(card, str(card_path(path)))

    def report(self, published: list, metrics: dict, checks: dict, latency: dict, machine: dict,
               int8_status: dict) -> dict:
        for p in published:
            lat = latency[p]["batch_1"]["median_ms"]
            flip = f" (flip test {metrics[p]['flip_test']['AP']:.4f})" if "flip_test" in metrics[p] else ""
            print(f"{self.cls} {p}: OKS AP {metrics[p]['AP']:.4f}{flip}, max |diff| vs PyTorch "
                  f"{checks[p]['max_abs_diff']:.3g}, {lat:.1f} ms / crop on {machine['cpu']}")
        return {"published": published, "metrics": metrics, "int8": int8_status}

    def publish(self, files: dict) -> None:
        turn_file = self.turn.file if self.turn else None
        publish_staged({**files, **({"turn": turn_file} if turn_file else {})}, self.out,
                       model_stem(self.cls, "int8"), self.stage, turn_stem(self.cls))


def publish_staged(files: dict, out: Path, int8_stem: str, stage: Path, turn_stem_: str | None = None) -> None:
    """Move staged models and their cards into the zoo folder; drop a published INT8 model
    (`int8_stem`) when this export refused INT8, and a turn model (`turn_stem_`) when this
    export has none; remove the staging folder."""
    for f in files.values():
        for src in (f, f.with_suffix(".json")):
            make_readable(src)
            os.replace(src, out / src.name)
    for key, stem in (("int8", int8_stem), ("turn", turn_stem_)):
        if stem and key not in files:
            for suffix in (".onnx", ".json"):
                (out / f"{stem}{suffix}").unlink(missing_ok=True)
    shutil.rmtree(stage, ignore_errors=True)


def _plain(obj):
    """JSON-safe copy of checkpoint metrics (numbers, strings, lists, dicts)."""
    return json.loads(json.dumps(obj, default=lambda o: float(o) if hasattr(o, "__float__") else str(o)))


# ---------------------------------------------------------------- the zoo folder
def readme(cards: list[dict]) -> str:
    lines = ["# Model zoo", "",
             "Generated by `python -m export.zoo` (`make export-jetson`); every model has its card beside it "
             "(`MODEL.json`, fields in docs/formats/model_cards.md). Trained only on synthetic images "
             "from this project's generator. Verify files with `sha256sum -c SHA256SUMS`; build TensorRT "
             "engines on the Jetson with `./build_engines.sh` (docs/export.md).", ""]
    seg = [c for c in cards if c.get("task") == SEG_TASK]
    turn = [c for c in cards if c.get("task") == TURN_TASK]
    keypoints = [c for c in cards if c.get("task") not in (SEG_TASK, TURN_TASK)]
    if keypoints or not seg:
        lines += ["| model | class | precision | input (WxH) | OKS AP (val) | AP50 | OKS AP, flip test "
                  "| CPU latency 1 crop | 6 crops | machine |", "|---|---|---|---|---|---|---|---|---|---|"]
    for c in keypoints:
        lat, m = c.get("latency") or {}, c.get("metrics") or {}
        lines.append(f"| {c['model_file']} | {c['class']} | {c['precision']} | {c['input_width']}x{c['input_height']} "
                     f"| {_fmt(m.get('oks_ap'))} | {_fmt(m.get('ap50'))} | {_fmt((m.get('flip_test') or {}).get('oks_ap'))} "
                     f"| {_ms(lat, 'batch_1')} | {_ms(lat, 'batch_6')} | {_machine(c)} |")
    if seg:
        lines += ([""] if keypoints else []) + [
                  "Segmentation (whole image; `classes` in the card, index = output channel; mIoU over the "
                  "classes present in the validation sets):", "",
                  "| model | classes | precision | input (WxH) | mIoU (val) | pixel accuracy | CPU latency 1 image "
                  "| machine |", "|---|---|---|---|---|---|---|---|"]
        for c in seg:
            lat, m = c.get("latency") or {}, c.get("metrics") or {}
            lines.append(f"| {c['model_file']} | {', '.join(c.get('classes', []))} | {c['precision']} "
                         f"| {c['input_width']}x{c['input_height']} | {_fmt(m.get('mIoU'))} "
                         f"| {_fmt(m.get('pixel_accuracy'))} | {_ms(lat, 'batch_1')} | {_machine(c)} |")
    if turn:
        lines += ["", "Turn models (runtime.edge.orientation, training.orientation): the quarter turn that sets each box's "
                  "object upright before the keypoint crop; the keypoint cards' `metrics` are measured with them "
                  "(`metrics.turns`; `metrics.without_turn_model`: the same file on unturned crops):", "",
                  "| model | class | input (WxH) | turn accuracy: all / upright / lying (val) | lying objects turned "
                  "| upright objects turned | CPU latency 1 crop | machine |", "|---|---|---|---|---|---|---|---|"]
        for c in turn:
            lat, m = c.get("latency") or {}, c.get("metrics") or {}
            lines.append(f"| {c['model_file']} | {c['class']} | {c['input_width']}x{c['input_height']} "
                         f"| {_fmt(m.get('accuracy'))} / {_fmt(m.get('upright_accuracy'))} / {_fmt(m.get('lying_accuracy'))} "
                         f"| {m.get('lying_turned', '-')} of {m.get('lying', '-')} | {m.get('upright_turned', '-')} of "
                         f"{m.get('upright', '-')} | {_ms(lat, 'batch_1')} | {_machine(c)} |")
    refusals = {("segmentation" if c.get("task") == SEG_TASK else c["class"]): c["zoo"]["int8"] for c in cards
                if c.get("zoo", {}).get("int8", {}).get("published") is False}
    if refusals:
        lines += ["", "## INT8 not published", ""]
        lines += [f"- {cls}: {status['reason']}" for cls, status in sorted(refusals.items())]
    lines += ["", "Latency: ONNX Runtime CPUExecutionProvider, median of timed runs after a warm-up, on the "
              "machine named (not a Jetson). INT8 QDQ models are built for TensorRT; on a CPU they are often "
              "slower than FP32.", ""]
    return "\n".join(lines)


def _machine(card: dict) -> str:
    machine = card.get("machine") if isinstance(card.get("machine"), dict) else {}
    return f"{machine.get('cpu', 'unknown')}, {machine.get('intra_op_threads', '?')} thread(s)"


def _fmt(v) -> str:
    return f"{v:.4f}" if isinstance(v, (int, float)) else "unknown"


def _ms(lat: dict, key: str) -> str:
    v = lat.get(key, {}).get("median_ms") if isinstance(lat, dict) else None
    return f"{v:.1f} ms" if isinstance(v, (int, float)) else "-"


def with_published_entries(cfg: dict, out: Path) -> dict:
    """`cfg` with the entry of every class this run left out (`classes.<c>: null`, e.g. because
    its checkpoint is not on this machine) whose models are still in the zoo taken from the
    zoo's previous export_config.yaml: that file keeps saying what made each model present."""
    old_path = out / "export_config.yaml"
    if not old_path.is_file():
        return cfg
    old = load_config(old_path)
    cfg = copy.deepcopy(cfg)
    cfg["classes"] = cfg.get("classes") or {}
    for cls, entry in (old.get("classes") or {}).items():
        if entry and not cfg["classes"].get(cls) and (out / f"{model_stem(cls, 'fp32')}.json").is_file():
            cfg["classes"][cls] = entry
    return cfg


def write_index(out: Path, cfg: dict) -> None:
    """README.md, build_engines.sh, export_config.yaml and SHA256SUMS from the cards present."""
    cards = zoo_cards(out)
    atomic_write_text(out / "README.md", readme(cards))
    e = cfg["engines"]
    script = out / "build_engines.sh"
    atomic_write_text(script, build_engines_script(cards, int(e["min_batch"]), int(e["opt_batch"]),
                                                   int(e["max_batch"]), int(e["workspace_mib"]),
                                                   int(e.get("seg_max_batch", 1))))
    save_config(with_published_entries(cfg, out), out, "export_config.yaml")
    publish_provenance(out, cfg)
    sums = [f"{sha256_file(p)}  {p.name}" for p in sorted(out.iterdir())
            if p.is_file() and not p.name.startswith(".") and p.name != "SHA256SUMS"]
    atomic_write_text(out / "SHA256SUMS", "\n".join(sums) + "\n")
    for name in ("README.md", "build_engines.sh", "export_config.yaml", "SHA256SUMS"):
        make_readable(out / name)


def remeasure_latency(out: Path, cfg: dict) -> list[str]:
    """Time every model in the zoo again on this machine (`latency` settings) and rewrite the
    cards' `latency` and `machine`, then the index; models, metrics and everything else stay.
    For an export that ran on a busy machine, or to record a user's own machine."""
    lat = cfg["latency"]
    machine = machine_description(int(lat["threads"]))
    done = []
    for card_json in sorted(out.glob("*.json")):
        card = read_card(card_json)
        model = out / str(card.get("model_file", ""))
        if not isinstance(card.get("latency"), dict) or not model.is_file():
            continue
        sizes = sorted(int(k.split("_", 1)[1]) for k in card["latency"] if k.startswith("batch_"))
        card["latency"] = measure_latency(model, sizes, int(lat["warmup"]), int(lat["runs"]), int(lat["threads"]))
        card["machine"] = machine
        write_card(card_json, card)
        done.append(model.name)
        print(f"{model.name}: " + ", ".join(f"{k} {v['median_ms']:.1f} ms" for k, v in card["latency"].items()))
    write_index(out, cfg)
    return done


def clean_graphs(out: Path, cfg: dict) -> list[str]:
    """Rewrite every ONNX file of the zoo that is not TensorRT-clean (export.graph_passes: nodes
    sorted, INT32 bias DequantizeLinear folded into float initializers; the values the model
    computes stay the same) and bring its card along: `sha256` and, for INT8, the
    `quantization.graph` inspect_qdq reports. Then the index. For a zoo exported before the
    exporter wrote clean files; the latency is re-timed with --remeasure-latency."""
    from export.graph_passes import clean_file

    done = []
    for card_json in sorted(out.glob("*.json")):
        card = read_card(card_json)
        model = out / str(card.get("model_file", ""))
        if not (model.suffix == ".onnx" and model.is_file()):
            continue
        changes = clean_file(model)
        if not changes["rewritten"]:
            continue
        card["sha256"] = sha256_file(model)
        if isinstance(card.get("quantization"), dict) and "graph" in card["quantization"]:
            card["quantization"]["graph"] = inspect_qdq(model)
            card["quantization"]["biases"] = FLOAT_BIASES
        write_card(card_json, card)
        done.append(model.name)
        print(f"{model.name}: rewritten ({changes})")
    write_index(out, cfg)
    return done


def segmentation_entry(cfg: dict, out: Path, force: bool = False, progress: bool = True) -> dict | None:
    """The segmentation model (`segmentation.checkpoint`, a training.segmentation checkpoint) into
    the zoo by export.segmentation; None when none is configured or the file is missing."""
    path = (cfg.get("segmentation") or {}).get("checkpoint")
    if not path:
        print("segmentation: no checkpoint configured (segmentation.checkpoint); skipped")
        return None
    if not resolve(path).is_file():
        print(f"segmentation: {resolve(path)} not found; skipped")
        return None
    from export.segmentation import export_segmentation

    return export_segmentation(cfg, out, force, progress)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(p, "export.yaml")
    p.add_argument("--force", action="store_true", help="re-export classes that are up to date")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--add-turn", metavar="CLASS", default=None,
                   help="only add classes.CLASS.turn_checkpoint's turn model to the published zoo, measured with "
                        "the class's published keypoint files (export.turns); the keypoint models stay")
    p.add_argument("--remeasure-latency", action="store_true",
                   help="only time the zoo's models again on this machine and rewrite their cards' latency")
    p.add_argument("--clean-graphs", action="store_true",
                   help="only rewrite the zoo's ONNX files that fail onnx.checker's full check or carry INT32 "
                        "bias DequantizeLinear (export.graph_passes) and update their cards' sha256 and graph")
    return p


def main(args) -> dict:
    cfg = load_config(args.config, args.overrides)
    out = resolve(cfg["out"])
    if (args.remeasure_latency or args.add_turn or args.clean_graphs) and not out.is_dir():
        raise ZooError(f"{args.config}: field 'out': {out} is not a zoo folder")
    if args.clean_graphs:
        return {"rewritten": clean_graphs(out, cfg)}
    if args.remeasure_latency:
        return {"remeasured": remeasure_latency(out, cfg)}
    if args.add_turn:
        from export.turns import add_turn_model

        return {args.add_turn: add_turn_model(cfg, out, args.add_turn, not args.no_progress)}
    entries = {cls: e for cls, e in (cfg.get("classes") or {}).items() if e}
    for cls, entry in entries.items():
        if not entry.get("checkpoint"):
            raise ZooError(f"{args.config}: field 'classes.{cls}.checkpoint' missing")
    # A class not trained yet is left out (`make train CLASS=chair` then `make export-jetson`
    # exports the chair); with nothing at all to export, the error names every missing file.
    missing = {cls: resolve(e["checkpoint"]) for cls, e in entries.items() if not resolve(e["checkpoint"]).is_file()}
    for cls, path in missing.items():
        print(f"{cls}: classes.{cls}.checkpoint {path} not found; skipped (train it with `make train CLASS={cls}`)")
        del entries[cls]
    seg_path = (cfg.get("segmentation") or {}).get("checkpoint")
    if not entries and not (seg_path and resolve(seg_path).is_file()):
        named = [f"classes.{c}.checkpoint: {p} not found" for c, p in missing.items()]
        named += [f"segmentation.checkpoint: {resolve(seg_path)} not found"] if seg_path else []
        raise ZooError(f"{args.config}: nothing to export (" + ("; ".join(named) or "no class and no segmentation "
                       "checkpoint configured") + "); train with `make train CLASS=<class>` / `make segment`")
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for cls, entry in entries.items():
        job = ClassExport(cls, entry, cfg, out)
        if not args.force and up_to_date(out, cls, job.ckpt_sha, job.digest):
            print(f"{cls}: up to date in {out} (checkpoint and settings unchanged); --force to redo")
            results[cls] = {"skipped": True}
            continue
        results[cls] = job.run(progress=not args.no_progress)
    seg = segmentation_entry(cfg, out, args.force, not args.no_progress)
    if seg is not None:
        results["segmentation"] = seg
    write_index(out, cfg)
    print(f"zoo: {out} ({len(zoo_cards(out))} models)")
    return results


def cli(argv=None) -> None:
    try:
        main(get_args_parser().parse_args(argv))
    except ZooError as e:
        raise SystemExit(f"export.zoo: {e}") from None


if __name__ == "__main__":
    cli(sys.argv[1:])
