"""Turn models: the turn kind of the export sequence, and one model with its card alone.

    python -m export.turns --checkpoint RUN/last.pt --out turn_chair_fp32.onnx [--compute "..."]
    python -m export.zoo --add-turn chair --set classes.chair.turn_checkpoint=RUN/last.pt \
        [--set classes.chair.turn_compute="..."] [--set classes.chair.turn_min_prob=0.5]

`TurnExport` is the turn kind of export.sequence: FP32 only (`precisions`), and gated as a whole
(GATE_EXPORT) on the keypoint OKS AP its turns give, not on an INT8 copy of its own. A turn model
(training.orientation) trains apart from the keypoint network, so it can come later than the
keypoint models it serves, and their checkpoints need not be on the machine: `add_turn_model`
runs the sequence for a published zoo. It measures the class's published keypoint files (FP32,
FP16, INT8) on their cards' validation split with the turn model's turns and without them, and
rewrites the cards' metrics as a full export with `classes.<c>.turn_checkpoint` would (metrics:
with the turns; metrics.without_turn_model: without). The gate refuses (and the zoo stays as it
was) when the turns lower the FP32 model's OKS AP, plain or with the flip test, or when INT8 with
the turns falls outside the INT8 gate: a turn model is published only where it helps. In a full
export (export.zoo.ClassExport) the class's keypoint kind exports its turn model through the same
kind's export, latency and card steps, before it evaluates its own files with the turns.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from export.gate import gate_both, int8_gate
from export.latency import measure_latency
from export.onnx_export import export_onnx
from export.sequence import GATE_EXPORT, ExportSequence
from export.zoo import (ZooError, _scores, card_metrics, evaluate_model, make_readable, model_stem, resolve,
                        shown, turn_stem, write_index)
from edgemap.fileio import sha256_file
from edgemap.model_card import PRECISIONS, card_path, check_card, read_card, write_card


def export_turn_model(checkpoint: str | Path, out: str | Path, compute: str | None = None) -> dict:
    """Write the ONNX turn model of a training.orientation checkpoint and its card
    (runtime.edge.orientation's fields) beside it; atomic. Returns the card."""
    from training.orientation import load_net

    net, ckpt = load_net(checkpoint)
    out = Path(out)
    s = int(ckpt["input_size"])
    export_onnx(net, out, (s, s), output_name="logits")
    card = {"model_file": out.name, "task": "upright_turn", "class": ckpt["class"], "precision": "fp32",
            "input_width": s, "input_height": s, "color_order": "RGB", "mean": ckpt["mean"], "std": ckpt["std"],
            "pixel_scale": "pixel / 255 then (x - mean) / std", "type": "turn",
            "crop": {"padding": ckpt["padding"], "shape": "square of the box's longer side, unturned"},
            "output": {"type": "turn_logits", "name": "logits",
                       "turns": "softmax over 4 classes: quarter turns counter-clockwise in the image (0-3) that "
                                "make the object upright; take a turn other than 0 only when sure (min_prob)"},
            "sha256": sha256_file(out),
            "source_checkpoint": {"path": str(checkpoint), "sha256": sha256_file(checkpoint), "step": ckpt["step"],
                                  "args": ckpt.get("args")},
            "training_data": {**ckpt["data"], "compute": compute or "unknown"},
            "training_metrics": ckpt.get("metrics")}
    write_card(card_path(out), card)
    return card


def turn_gate(plain: dict, turned: dict) -> tuple[bool, str]:
    """(passed, reason): the turns must not lower the FP32 model's OKS AP, plain nor with the
    flip test where both were measured (training.evaluate metrics dicts)."""
    pairs = [("OKS AP", plain["AP"], turned["AP"])]
    if "flip_test" in plain and "flip_test" in turned:
        pairs.append(("flip-test OKS AP", plain["flip_test"]["AP"], turned["flip_test"]["AP"]))
    parts = [f"{name} {a:.4f} -> {b:.4f} with the turns" for name, a, b in pairs]
    passed = all(b >= a for _, a, b in pairs)
    return passed, "; ".join(parts) + ("" if passed else "; the turns lower it, turn model not published")


def checked_turn_checkpoint(cls: str, entry: dict) -> Path | None:
    """`classes.<cls>.turn_checkpoint` resolved, checked to exist and to be this class's turn
    model (training.orientation); None when the entry names none."""
    if not entry.get("turn_checkpoint"):
        return None
    ckpt_path = resolve(entry["turn_checkpoint"])
    if not ckpt_path.is_file():
        raise ZooError(f"classes.{cls}.turn_checkpoint: {ckpt_path} not found")
    from training.orientation import load_net

    _, ckpt = load_net(ckpt_path)
    if ckpt.get("class") != cls:
        raise ZooError(f"{ckpt_path}: field 'class' is {ckpt.get('class')!r}, config entry is {cls!r}")
    return ckpt_path


def _published(out: Path, cls: str) -> dict[str, tuple[Path, dict]]:
    found = {}
    for p in PRECISIONS:
        card_json = out / f"{model_stem(cls, p)}.json"
        if card_json.is_file() and (out / f"{model_stem(cls, p)}.onnx").is_file():
            found[p] = (card_json.with_suffix(".onnx"), read_card(card_json))
    if "fp32" not in found:
        raise ZooError(f"{out}: no {model_stem(cls, 'fp32')}.onnx with its card; export the class first "
                       "(python -m export.zoo)")
    return found


def _validation_paths(cls: str, entry: dict, card_path: Path, card: dict) -> dict:
    """The split the published card was measured on (or the entry's val_ann / val_images)."""
    m = card.get("metrics") or {}
    paths = {}
    for key, field in (("val_ann", "split"), ("val_images", "images")):
        value = entry.get(key) or m.get(field)
        if not value:
            raise ZooError(f"{card_path}: field 'metrics.{field}' missing (or set classes.{cls}.{key})")
        paths[key] = resolve(value)
        if not paths[key].exists():
            raise ZooError(f"{card_path}: field 'metrics.{field}': {paths[key]} not found on this machine "
                           f"(render the split, or set classes.{cls}.{key})")
    return paths


class TurnExport(ExportSequence):
    """A class's turn model through the export sequence (export.sequence): FP32 only, gated on
    the OKS AP of the class's keypoint models with its turns against without them.

    `checkpoint` is checked_turn_checkpoint's; `paths` holds the validation split (val_ann,
    val_images) its turns are measured on; `keypoints`, precision -> (file, card), the published
    keypoint models it is gated with and whose cards it rewrites (add_turn_model). A full export
    (export.zoo.ClassExport) builds it with no `keypoints` and runs `export_float` and
    `finish_card` in its own staging folder."""

    precisions = ("fp32",)
    gated = GATE_EXPORT

    def __init__(self, cls: str, entry: dict, cfg: dict, out: Path, checkpoint: Path, paths: dict, stage: Path,
                 keypoints: dict[str, tuple[Path, dict]] | None = None):
        self.cls, self.entry, self.cfg, self.out, self.stage = cls, entry, cfg, Path(out), stage
        self.checkpoint, self.paths = checkpoint, paths  # checkpoint: checked_turn_checkpoint's
        self.keypoints = keypoints or {}
        self.file = stage / f"{turn_stem(cls)}.onnx"
        self.turns: np.ndarray | None = None  # its quarter turns for the validation annotations
        self.measured: dict[str, dict] = {}  # precision -> {"with", "without"} training.evaluate metrics
        self._staged: list[Path] = []  # the keypoint cards other_cards staged

    @classmethod
    def into_zoo(cls_, cfg: dict, out: Path, cls: str) -> "TurnExport":
        """The kind for `classes.<cls>.turn_checkpoint` and the class's keypoint models published in `out`."""
        entry = (cfg.get("classes") or {}).get(cls) or {}
        if not entry.get("turn_checkpoint"):
            raise ZooError(f"--add-turn {cls}: field 'classes.{cls}.turn_checkpoint' is not set")
        checkpoint = checked_turn_checkpoint(cls, entry)
        files = _published(out, cls)
        paths = _validation_paths(cls, entry, files["fp32"][0].with_suffix(".json"), files["fp32"][1])
        return cls_(cls, entry, cfg, out, checkpoint, paths, out / f".staging-turn-{cls}", files)

    label = property(lambda self: f"turn model {self.cls}")

    def turns_info(self) -> dict:
        """The keypoint cards' `metrics.turns`."""
        return {"model": self.file.name, "turned": int(np.count_nonzero(self.turns)), "of": int(len(self.turns))}

    # ------------------------------------------------------------ the export sequence's hooks (export.sequence)
    def export_float(self, step) -> tuple[dict, dict]:
        """The turn model as ONNX with its card (its accuracy on the validation split against the
        labels' turns), and its turns for the validation annotations in the order
        export.zoo.evaluate_model's dataset reads them."""
        from runtime.edge.orientation import choose_turns
        from training.data import TopDownDataset
        from training.evaluate import tilt_deg, turn_probabilities
        from training.orientation import turn_metrics
        from training.transforms import CropConfig

        card = export_turn_model(self.checkpoint, self.file, self.entry.get("turn_compute"))
        ds = TopDownDataset(self.paths["val_ann"], self.paths["val_images"], self.cls, CropConfig(32, 32), None,
                            min_keypoints=0, turns="label")
        probs = turn_probabilities(self.file, ds, int(self.cfg["evaluation"]["threads"]), progress=False)
        min_prob = float(self.entry.get("turn_min_prob", 0.5))
        tilts = np.array([tilt_deg(a, ds.coco.imgs[a["image_id"]]) or 0.0 for a in ds.anns])
        card["metrics"] = {**turn_metrics(probs, ds.turns, tilts, min_prob), "split": shown(self.paths["val_ann"]),
                           "labels": "training.transforms.upright_turn of the 3D labels"}
        card["min_prob"] = min_prob
        self._card, self.turns = card, choose_turns(probs, min_prob)
        step("exported fp32")
        return {"fp32": self.file}, {"fp32": None}

    def evaluate_float(self, files: dict, step) -> dict:
        """The keypoint models measured with the turns and without; the turn model's own metrics
        are its card's."""
        ev = self.cfg["evaluation"]
        for p, (f, _) in self.keypoints.items():
            self.measured[p] = {}
            for key, t in (("without", None), ("with", self.turns)):
                self.measured[p][key] = evaluate_model(f, self.paths["val_ann"], self.paths["val_images"],
                                                       int(ev["batch_size"]), int(ev["threads"]),
                                                       bool(ev.get("flip_test", True)), t)
                step(f"{p} {key} turns: AP {self.measured[p][key]['AP']:.4f}", 0)
        step("evaluated the keypoint models with and without the turns")
        return {"fp32": self._card["metrics"]}

    def gate_inputs(self, metrics: dict) -> tuple[dict, dict]:
        return ({p: m["without"] for p, m in self.measured.items()},
                {p: m["with"] for p, m in self.measured.items()})

    def gate(self, reference: dict, candidate: dict) -> dict:
        """The turns must not lower FP32's OKS AP (turn_gate), and INT8 with the turns must stay
        within the INT8 gate of FP32 with them."""
        passed, reason = turn_gate(reference["fp32"], candidate["fp32"])
        if passed and "int8" in candidate:
            limit = float(self.cfg["int8"]["max_ap_drop_points"])
            w32, w8 = candidate["fp32"], candidate["int8"]
            gate = int8_gate(w32["AP"], w8["AP"], limit)
            if "flip_test" in w32 and "flip_test" in w8:
                gate = gate_both(gate, int8_gate(w32["flip_test"]["AP"], w8["flip_test"]["AP"], limit))
            passed, reason = gate.passed, f"{reason}; INT8 with the turns: {gate.reason}"
        return {"passed": passed, "reason": reason}

    def refusal(self, reason: str) -> str:
        return f"{self.cls}: TURN MODEL REFUSED - {reason}"

    def latency(self, path: Path) -> dict:
        lat = self.cfg["latency"]
        return measure_latency(path, lat["batch_sizes"], int(lat["warmup"]), int(lat["runs"]), int(lat["threads"]))

    def final_card(self, precision: str, path: Path, *, metrics: dict, check, latency: dict, machine: dict,
                   quantization: dict | None, extra_export: dict, notes: list, zoo: dict) -> dict:
        # A turn card is export_turn_model's with its validation metrics and timing; it has no
        # INT8 copy and no zoo section (the keypoint cards name it in metrics.turns).
        return {**self._card, "latency": latency, "machine": machine}

    def finish_card(self, machine: dict) -> None:
        """Inside another kind's sequence: the latency and card steps for the turn model."""
        card = self.final_card("fp32", self.file, metrics=self._card["metrics"], check=None,
                               latency=self.latency(self.file), machine=machine, quantization=None,
                               extra_export={}, notes=[], zoo={})
        write_card(card_path(self.file), card)

    def other_cards(self, machine: dict) -> dict[Path, dict]:
        cards = {}
        for p, (f, card) in self.keypoints.items():
            m = self.measured[p]
            metrics = card_metrics(m["with"], self.paths, card["metrics"].get("vs_pytorch"), self.turns_info())
            metrics["without_turn_model"] = {**_scores(m["without"]), **(
                {"flip_test": _scores(m["without"]["flip_test"])} if "flip_test" in m["without"] else {})}
            # The keypoint files were measured again here, perhaps on another machine than their export's.
            metrics["measured_on"] = machine["cpu"]
            card = {**card, "metrics": metrics}
            check_card(card, str(card_path(f)))
            cards[self.stage / card_path(f).name] = card
        self._staged = list(cards)
        return cards

    def publish(self, files: dict) -> None:
        # Moved in by rename, the turn model first: cards that name it never stand in the zoo without it.
        for src in (self.file, card_path(self.file), *self._staged):
            make_readable(src)
            os.replace(src, self.out / src.name)
        shutil.rmtree(self.stage, ignore_errors=True)

    def report(self, published: list, metrics: dict, checks: dict, latency: dict, machine: dict,
               status: dict) -> dict:
        flip = bool(self.cfg["evaluation"].get("flip_test", True))
        summary = {p: {"with": m["with"]["AP"], "without": m["without"]["AP"],
                       **({"flip_with": m["with"]["flip_test"]["AP"], "flip_without": m["without"]["flip_test"]["AP"]}
                          if flip else {})} for p, m in self.measured.items()}
        if status["published"]:
            print(f"{self.cls}: turn model {self.file.name} published from {shown(self.checkpoint)}; {status['reason']}")
        return {"published": status["published"], "reason": status["reason"], "metrics": summary}


def add_turn_model(cfg: dict, out: Path, cls: str, progress: bool = True) -> dict:
    """Publish classes.<cls>.turn_checkpoint into the zoo at `out` beside the class's keypoint
    models, measured with them (module docstring): the turn kind's sequence, then the zoo's
    index. Returns {"published", "reason", "metrics"}."""
    result = TurnExport.into_zoo(cfg, out, cls).run(progress)
    if result["published"]:
        write_index(out, cfg)
    return result


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m export.turns",
                                description="write a turn model's ONNX file and its card (export_turn_model)")
    p.add_argument("--checkpoint", required=True, help="training.orientation run checkpoint (RUN/last.pt)")
    p.add_argument("--out", required=True, help="the .onnx file; its card is written beside it")
    p.add_argument("--compute", default=None, help="the machine and time that trained it, for the card")
    return p


def main(argv=None) -> int:
    args = get_args_parser().parse_args(argv)
    export_turn_model(args.checkpoint, args.out, args.compute)
    out = Path(args.out)
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
