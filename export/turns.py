"""Turn models: export one with its card, or add one to a published zoo.

    python -m export.turns --checkpoint RUN/last.pt --out turn_chair_fp32.onnx [--compute "..."]
    python -m export.zoo --add-turn chair --set classes.chair.turn_checkpoint=RUN/last.pt \
        [--set classes.chair.turn_compute="..."] [--set classes.chair.turn_min_prob=0.5]

A turn model (training.orientation) trains apart from the keypoint network, so it can come
later than the keypoint models it serves, and their checkpoints need not be on the machine:
`add_turn_model` measures the class's published keypoint files (FP32, FP16, INT8) on their
cards' validation split with the turn model's turns and without them, and rewrites the cards'
metrics as a full export with `classes.<c>.turn_checkpoint` would (metrics: with the turns;
metrics.without_turn_model: without). It refuses (and leaves the zoo as it was) when the turns
lower the FP32 model's OKS AP, plain or with the flip test, or when INT8 with the turns falls
outside the INT8 gate: a turn model is published only where it helps.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from export.gate import gate_both, int8_gate
from export.latency import machine_description, measure_latency
from export.onnx_export import export_onnx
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


def export_turn(turn_ckpt: Path, path: Path, cls: str, entry: dict, paths: dict, threads: int = 0
                ) -> tuple[dict, np.ndarray]:
    """The turn model as ONNX at `path` with its card (its accuracy on the validation split
    against the labels' turns), and its turns for the validation annotations in the order
    export.zoo.evaluate_model's dataset reads them."""
    from export.zoo import shown
    from runtime.edge.orientation import choose_turns
    from training.data import TopDownDataset
    from training.evaluate import tilt_deg, turn_probabilities
    from training.orientation import turn_metrics
    from training.transforms import CropConfig

    card = export_turn_model(turn_ckpt, path, entry.get("turn_compute"))
    ds = TopDownDataset(paths["val_ann"], paths["val_images"], cls, CropConfig(32, 32), None,
                        min_keypoints=0, turns="label")
    probs = turn_probabilities(path, ds, threads, progress=False)
    min_prob = float(entry.get("turn_min_prob", 0.5))
    tilts = np.array([tilt_deg(a, ds.coco.imgs[a["image_id"]]) or 0.0 for a in ds.anns])
    card["metrics"] = {**turn_metrics(probs, ds.turns, tilts, min_prob), "split": shown(paths["val_ann"]),
                       "labels": "training.transforms.upright_turn of the 3D labels"}
    card["min_prob"] = min_prob
    return card, choose_turns(probs, min_prob)


def turn_gate(plain: dict, turned: dict) -> tuple[bool, str]:
    """(passed, reason): the turns must not lower the FP32 model's OKS AP, plain nor with the
    flip test where both were measured (training.evaluate metrics dicts)."""
    pairs = [("OKS AP", plain["AP"], turned["AP"])]
    if "flip_test" in plain and "flip_test" in turned:
        pairs.append(("flip-test OKS AP", plain["flip_test"]["AP"], turned["flip_test"]["AP"]))
    parts = [f"{name} {a:.4f} -> {b:.4f} with the turns" for name, a, b in pairs]
    passed = all(b >= a for _, a, b in pairs)
    return passed, "; ".join(parts) + ("" if passed else "; the turns lower it, turn model not published")


def _published(out: Path, cls: str) -> dict[str, tuple[Path, dict]]:
    from export.zoo import ZooError, model_stem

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
    from export.zoo import ZooError, resolve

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


def add_turn_model(cfg: dict, out: Path, cls: str, progress: bool = True) -> dict:
    """Publish classes.<cls>.turn_checkpoint into the zoo at `out` beside the class's keypoint
    models, measured with them (module docstring). Returns {"published", "reason", "metrics"}."""
    from tqdm import tqdm

    from export.zoo import (ZooError, _loud, _scores, card_metrics, evaluate_model, make_readable,
                            resolve, shown, turn_stem, write_index)

    entry = (cfg.get("classes") or {}).get(cls) or {}
    if not entry.get("turn_checkpoint"):
        raise ZooError(f"--add-turn {cls}: field 'classes.{cls}.turn_checkpoint' is not set")
    turn_ckpt = resolve(entry["turn_checkpoint"])
    if not turn_ckpt.is_file():
        raise ZooError(f"classes.{cls}.turn_checkpoint: {turn_ckpt} not found")
    files = _published(out, cls)
    paths = _validation_paths(cls, entry, files["fp32"][0].with_suffix(".json"), files["fp32"][1])
    ev = cfg["evaluation"]
    threads, flip = int(ev["threads"]), bool(ev.get("flip_test", True))
    stage = out / f".staging-turn-{cls}"
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir(parents=True)
    turn_file = stage / f"{turn_stem(cls)}.onnx"
    bar = tqdm(total=1 + 2 * len(files), desc=f"turn model {cls}", disable=not progress, leave=False)
    turn_card, turns = export_turn(turn_ckpt, turn_file, cls, entry, paths, threads)
    bar.update()
    measured = {}
    for p, (f, _) in files.items():
        measured[p] = {}
        for key, t in (("without", None), ("with", turns)):
            measured[p][key] = evaluate_model(f, paths["val_ann"], paths["val_images"], int(ev["batch_size"]),
                                              threads, flip, t)
            bar.set_postfix_str(f"{p} {key} turns: AP {measured[p][key]['AP']:.4f}")
            bar.update()
    bar.close()
    passed, reason = turn_gate(measured["fp32"]["without"], measured["fp32"]["with"])
    if passed and "int8" in measured:
        limit = float(cfg["int8"]["max_ap_drop_points"])
        w32, w8 = measured["fp32"]["with"], measured["int8"]["with"]
        gate = int8_gate(w32["AP"], w8["AP"], limit)
        if "flip_test" in w32 and "flip_test" in w8:
            gate = gate_both(gate, int8_gate(w32["flip_test"]["AP"], w8["flip_test"]["AP"], limit))
        passed, reason = gate.passed, f"{reason}; INT8 with the turns: {gate.reason}"
    summary = {p: {"with": m["with"]["AP"], "without": m["without"]["AP"],
                   **({"flip_with": m["with"]["flip_test"]["AP"], "flip_without": m["without"]["flip_test"]["AP"]}
                      if flip else {})} for p, m in measured.items()}
    if not passed:
        shutil.rmtree(stage, ignore_errors=True)
        _loud(f"{cls}: TURN MODEL REFUSED - {reason}")
        return {"published": False, "reason": reason, "metrics": summary}

    lat = cfg["latency"]
    machine = machine_description(int(lat["threads"]))
    turn_card["latency"] = measure_latency(turn_file, lat["batch_sizes"], int(lat["warmup"]), int(lat["runs"]),
                                           int(lat["threads"]))
    turn_card["machine"] = machine
    write_card(card_path(turn_file), turn_card)
    turns_info = {"model": turn_file.name, "turned": int(np.count_nonzero(turns)), "of": int(len(turns))}
    for p, (f, card) in files.items():
        m = measured[p]
        metrics = card_metrics(m["with"], paths, card["metrics"].get("vs_pytorch"), turns_info)
        metrics["without_turn_model"] = {**_scores(m["without"]), **(
            {"flip_test": _scores(m["without"]["flip_test"])} if "flip_test" in m["without"] else {})}
        # The keypoint files were measured again here, perhaps on another machine than their export's.
        metrics["measured_on"] = machine["cpu"]
        card = {**card, "metrics": metrics}
        check_card(card, str(card_path(f)))
        write_card(stage / card_path(f).name, card)
    # Everything is staged: move it in by rename, the turn model first (cards that name it
    # never stand in the zoo without it).
    for src in (turn_file, turn_file.with_suffix(".json"), *(stage / f.with_suffix(".json").name
                                                              for f, _ in files.values())):
        make_readable(src)
        os.replace(src, out / src.name)
    shutil.rmtree(stage, ignore_errors=True)
    write_index(out, cfg)
    print(f"{cls}: turn model {turn_file.name} published from {shown(turn_ckpt)}; {reason}")
    return {"published": True, "reason": reason, "metrics": summary}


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
