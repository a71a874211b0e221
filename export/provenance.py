"""What made each zoo model, in a form any machine can read: the PyTorch checkpoint published
beside its ONNX files, the recipe and its measured stages, and data named without one
machine's paths.

`publish_provenance(out, cfg)` runs over the zoo's cards when an export writes the index. A
card that still names a checkpoint on this machine (`source_checkpoint.path`: it was exported
just now) gets:
- `checkpoint_file`: the checkpoint copied into the zoo (keypoints_<class>.pt,
  keypoints_<class>_qat.pt for an INT8 model quantized from the quantization-aware copy,
  segmentation.pt, turn_<class>.pt) without optimizer state, and `checkpoint_sha256`; a
  fine-tune starts from that file (`model.init_from`);
- `recipe`: the recipe's name, file and SHA-256, and the wall time and machine of every stage
  that made the model (read from the recipe's provenance.json), when the export ran in one;
- paths inside the repository made relative to it, and `source_checkpoint.path` replaced by
  the published file.
Cards exported earlier (no local checkpoint path) stay as they are.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from export.card import sha256_file
from edgemap.config import REPO_ROOT
from edgemap.model_card import ModelCardError, read_card, write_card

# Optimizer and scheduler state: what a resumed run needs, not what a fine-tune starts from.
TRAINING_STATE = ("optimizer", "scheduler", "scaler", "rng")


def portable(value):
    """A path string as any checkout sees it: relative to the repository when inside it (the
    recipes' work folders, cache/, assets/). A path outside the repository (a user's own data
    folder) stays as given: it is where that data lives. Other values unchanged."""
    if not isinstance(value, str) or not value.startswith("/"):
        return value
    try:
        return str(Path(value).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return value


def _portable_tree(obj, keys=("path", "root", "roots", "extra_roots", "initialised_from", "train", "val", "split",
                              "images", "out", "init_from", "annotation_file", "calibration_split")):
    if isinstance(obj, dict):
        return {k: (_portable_tree(v, keys) if isinstance(v, (dict, list)) and k not in keys
                    else _portable_value(v) if k in keys else v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_portable_tree(v, keys) for v in obj]
    return obj


def _portable_value(v):
    if isinstance(v, list):
        return [_portable_value(x) for x in v]
    if isinstance(v, dict):
        return _portable_tree(v)
    return portable(v)


def checkpoint_stem(card: dict) -> str:
    """The published checkpoint's name (without .pt) for a card's model."""
    stem = Path(card["model_file"]).stem.rsplit("_", 1)[0]  # keypoints_chair_fp32 -> keypoints_chair
    if stem.startswith("turn_"):
        return stem
    if (card.get("quantization") or {}).get("from") == "qat":
        return f"{stem}_qat"
    return stem


def publish_checkpoint(src: Path, dest: Path) -> str:
    """Copy a checkpoint into the zoo without its training state; returns its SHA-256."""
    import torch

    state = torch.load(src, map_location="cpu", weights_only=False)
    if isinstance(state, dict):
        state = {k: v for k, v in state.items() if k not in TRAINING_STATE}
        state["published_from_sha256"] = sha256_file(src)
    tmp = dest.with_name(f".{dest.name}.tmp")
    torch.save(state, tmp)
    os.replace(tmp, dest)
    dest.chmod(0o644)
    return sha256_file(dest)


def recipe_record(cfg: dict, card: dict) -> dict | None:
    """The recipe section of a card: name, file, SHA-256 and the stages that made this model."""
    r = cfg.get("recipe") or {}
    if not r.get("name"):
        return None
    prov = {}
    if r.get("provenance") and Path(r["provenance"]).is_file():
        prov = json.loads(Path(r["provenance"]).read_text()).get("stages", {})
    cls = card.get("class")
    kind = "segmentation" if str(card.get("model_file", "")).startswith("segmentation") else "turn" \
        if str(card.get("model_file", "")).startswith("turn_") else "keypoints"

    def wanted(stage: str) -> bool:
        if stage.startswith("objects-") or stage == "export":
            return True
        if kind == "segmentation":
            return stage.startswith("data-") or stage == "segment"
        if kind == "turn":
            return stage.startswith((f"data-{cls}-", f"train-{cls}", f"turn-{cls}"))
        return stage.startswith((f"data-{cls}-", f"train-{cls}", f"qat-{cls}"))

    stages = {k: {"wall_min": v.get("wall_min"), "machine": v.get("machine"), "finished": v.get("finished")}
              for k, v in prov.items() if wanted(k)}
    return {"name": r["name"], "file": r.get("file"), "sha256": r.get("sha256"), "stages": stages}


def _compute_line(record: dict) -> str:
    parts = [f"{k} {v['wall_min']:.1f} min" for k, v in record["stages"].items() if isinstance(v.get("wall_min"), (int, float))]
    machines = sorted({v["machine"] for v in record["stages"].values() if v.get("machine")})
    return f"recipe {record['name']}: " + (", ".join(parts) or "stages not recorded") + \
        (f" on {'; '.join(machines)}" if machines else "")


def finalize_card(card: dict, out: Path, cfg: dict) -> dict | None:
    """The card with its checkpoint published and its provenance portable; None when the card
    names no checkpoint on this machine (exported earlier: left as it is)."""
    src = (card.get("source_checkpoint") or {}).get("path")
    if not src or not (Path(src) if Path(src).is_absolute() else REPO_ROOT / src).is_file():
        return None
    src_path = Path(src) if Path(src).is_absolute() else REPO_ROOT / src
    name = f"{checkpoint_stem(card)}.pt"
    dest = out / name
    # Several cards share one checkpoint (FP32 and FP16): copy it once per source checkpoint.
    if dest.is_file() and _published_from(dest) == sha256_file(src_path):
        card_sha = sha256_file(dest)
    else:
        card_sha = publish_checkpoint(src_path, dest)
    card = _portable_tree(card)
    card["source_checkpoint"].pop("path", None)
    card["source_checkpoint"]["file"] = name
    card["checkpoint_file"] = name
    card["checkpoint_sha256"] = card_sha
    record = recipe_record(cfg, card)
    if record is not None:
        card["recipe"] = record
        if isinstance(card.get("training_data"), dict):
            card["training_data"]["compute"] = _compute_line(record)
    return card


def _published_from(path: Path) -> str | None:
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception:  # an unreadable file is simply published again
        return None
    return state.get("published_from_sha256") if isinstance(state, dict) else None


def publish_provenance(out: Path, cfg: dict) -> list[str]:
    """Finalize every card in the zoo that was exported from a checkpoint on this machine;
    returns the checkpoint files written or kept."""
    files = []
    for card_path in sorted(out.glob("*.json")):
        try:
            card = read_card(card_path)
        except ModelCardError:  # not a card: the zoo's other JSON files
            continue
        if "model_file" not in card:
            continue
        done = finalize_card(card, out, cfg)
        if done is None:
            continue
        write_card(card_path, done)
        files.append(done["checkpoint_file"])
    return sorted(set(files))


def main(argv=None) -> int:
    """`python -m export.provenance publish-checkpoint SRC DEST [SRC DEST ...]`: each SRC
    without its optimizer state at its DEST (what a fine-tune starts from); prints one SHA-256
    per line. The GPU round (pipeline gpu-round) runs it, as the pipeline imports no torch."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m export.provenance", description=main.__doc__)
    p.add_argument("command", choices=("publish-checkpoint",))
    p.add_argument("paths", nargs="+", metavar="SRC DEST")
    args = p.parse_args(argv)
    if len(args.paths) % 2:
        raise SystemExit("publish-checkpoint: give SRC DEST pairs")
    pairs = [(Path(a), Path(b)) for a, b in zip(args.paths[::2], args.paths[1::2])]
    for src, _ in pairs:
        if not src.is_file():
            raise SystemExit(f"{src}: checkpoint not found")
    for src, dest in pairs:
        print(publish_checkpoint(src, dest), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
