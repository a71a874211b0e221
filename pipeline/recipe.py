"""A recipe file (configs/recipes/<name>.yaml; docs/recipes.md) read, checked and turned into the
ordered stages that make a zoo. Each stage is the stage's own command line (scenegen,
training, export), so what a recipe runs is what a user would type.

Errors name the recipe file and the field. Nothing here imports torch or bpy: the stages run in
their own processes.
"""
from __future__ import annotations

import hashlib
import json
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from edgemap.config import REPO_ROOT

RECIPE_DIR = REPO_ROOT / "configs" / "recipes"
CLASSES = ("chair", "table")
PUBLISHED = "published"  # init_from: the checkpoint of the zoo the recipe starts from
TRAIN_MODES = ("frames", "crops")  # data.train_mode: how the keypoint training sets are rendered (render.mode)


class RecipeError(ValueError):
    pass


@dataclass
class Stage:
    """One step of a recipe: a command, the folder it fills, and how to tell it is complete."""

    name: str
    cmd: list[str]
    output: Path  # the file or folder the stage produces
    resume_flag: str | None = None  # added to cmd when a cut run left its checkpoint
    resume_file: Path | None = None
    expect_min: float = 1.0  # measured minutes on the reference machine, for the ETA
    after: list[str] = field(default_factory=list)  # stages whose output this one reads

    def command(self) -> list[str]:
        cmd = list(self.cmd)
        if self.resume_flag and self.resume_file is not None and self.resume_file.is_file():
            cmd.append(self.resume_flag)
        return cmd

    def shell(self) -> str:
        return " ".join(shlex.quote(c) for c in self.command())


def resolve(path: str | Path) -> Path:
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p


def recipe_path(name_or_path: str) -> Path:
    """configs/recipes/<name>.yaml for a bare name, else the path given."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.parent != Path("."):
        return resolve(p)
    return RECIPE_DIR / f"{name_or_path}.yaml"


def load_recipe(name_or_path: str) -> dict:
    path = recipe_path(name_or_path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        known = ", ".join(sorted(p.stem for p in RECIPE_DIR.glob("*.yaml")))
        raise RecipeError(f"{path}: recipe not found (recipes: {known})") from None
    except yaml.YAMLError as e:
        raise RecipeError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(doc, dict):
        raise RecipeError(f"{path}: top level must be a mapping")
    check_recipe(doc, path)
    doc["_path"] = str(path)
    doc["_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return doc


# The keys a recipe may hold, section by section: a typo is an error, not a silent default.
SCHEMA = {
    "": {"name", "description", "work", "objects", "data", "train", "qat", "segment", "turn", "export",
         "expected_minutes"},
    "objects": {"catalogue", "per_style", "val_catalogue", "val_per_style"},
    "data": {"workers", "set", "train_mode", "chair", "table", "recordings"},
    "data.class": {"train_images", "val_images", "seed", "val_seed", "segment_images", "set"},
    "data.recordings": {"count", "frames", "seed", "width", "height", "set"},
    "train": {"config", "set", "launcher", "chair", "table"},
    "train.class": {"init_from", "set"},
    "qat": {"config", "set", "launcher", "chair", "table"},
    "qat.class": {"set"},
    "segment": {"config", "init_from", "set", "launcher"},
    "turn": {"chair", "table"},
    "turn.class": {"steps", "batch_size", "lr", "eval_every", "init_from"},
    "export": {"config", "set"},
}


def _keys(section: dict, allowed: set, where: str, path: Path) -> None:
    if not isinstance(section, dict):
        raise RecipeError(f"{path}: field '{where}' must be a mapping")
    extra = sorted(set(section) - allowed)
    if extra:
        raise RecipeError(f"{path}: field '{where + '.' if where else ''}{extra[0]}' is not a recipe field "
                          f"(known: {', '.join(sorted(allowed))})")


def check_recipe(doc: dict, path: Path) -> None:
    _keys(doc, SCHEMA[""], "", path)
    for key in ("name", "work", "data", "train", "export"):
        if key not in doc:
            raise RecipeError(f"{path}: field '{key}' missing")
    for sec in ("objects", "data", "train", "qat", "segment", "turn", "export"):
        if doc.get(sec) is not None:
            _keys(doc[sec], SCHEMA[sec], sec, path)
    for sec in ("data", "train", "qat", "turn"):
        for cls in CLASSES:
            entry = (doc.get(sec) or {}).get(cls)
            if entry is not None:
                _keys(entry, SCHEMA[f"{sec}.class"], f"{sec}.{cls}", path)
    if (doc["data"] or {}).get("recordings") is not None:
        _keys(doc["data"]["recordings"], SCHEMA["data.recordings"], "data.recordings", path)
    for cls in CLASSES:
        d = doc["data"].get(cls)
        if d is None:
            continue
        for k in ("train_images", "val_images", "seed", "segment_images"):
            if k == "segment_images" and k not in d:
                continue
            if not isinstance(d.get(k), int) or isinstance(d.get(k), bool) or d[k] < 0:
                raise RecipeError(f"{path}: field 'data.{cls}.{k}' must be a non-negative integer")
    mode = (doc["data"] or {}).get("train_mode", "frames")
    if mode not in TRAIN_MODES:
        raise RecipeError(f"{path}: field 'data.train_mode' must be one of {', '.join(TRAIN_MODES)}, not {mode!r}")
    for where, value in _set_lists(doc):
        if not isinstance(value, list) or not all(isinstance(v, str) and "=" in v for v in value):
            raise RecipeError(f"{path}: field '{where}' must be a list of 'key=value' strings")


def _set_lists(doc: dict):
    for sec in ("data", "train", "qat", "segment", "export"):
        s = doc.get(sec) or {}
        if "set" in s:
            yield f"{sec}.set", s["set"]
        for cls in CLASSES:
            if isinstance(s.get(cls), dict) and "set" in s[cls]:
                yield f"{sec}.{cls}.set", s[cls]["set"]
    rec = (doc.get("data") or {}).get("recordings") or {}
    if "set" in rec:
        yield "data.recordings.set", rec["set"]


def _sets(items) -> list[str]:
    return [a for item in (items or []) for a in ("--set", item)]


def _launcher(section: dict) -> list[str]:
    """How a trainer starts: this Python, or e.g. `torchrun --nproc_per_node 4` (DDP on GPUs)."""
    launcher = section.get("launcher")
    return shlex.split(launcher) if launcher else [sys.executable]


def published_checkpoint(base_zoo: Path, kind: str) -> str:
    """The checkpoint a run starts from with `init_from: published`: the zoo's .pt beside its
    ONNX (keypoints_<class>.pt, segmentation.pt), else, for a zoo exported before it published
    checkpoints, its FP32 ONNX file (the trainers warm-start from it)."""
    for name in (f"{kind}.pt", f"{kind}_fp32.onnx"):
        if (base_zoo / name).is_file():
            return str(base_zoo / name)
    raise RecipeError(f"init_from: published: {base_zoo} has neither {kind}.pt nor {kind}_fp32.onnx")


def _init(value, base_zoo: Path, kind: str) -> str | None:
    if value in (None, "null", ""):
        return None
    return published_checkpoint(base_zoo, kind) if value == PUBLISHED else str(resolve(value))


def build_stages(doc: dict, zoo: Path, base_zoo: Path | None = None) -> list[Stage]:
    """The recipe's stages in the order they run. zoo: the folder the export writes; base_zoo:
    where `init_from: published` looks (assets/zoo by default)."""
    py = sys.executable
    work = resolve(doc["work"])
    base_zoo = base_zoo or REPO_ROOT / "assets" / "zoo"
    expect = doc.get("expected_minutes") or {}
    stages: list[Stage] = []

    def add(stage: Stage) -> Stage:
        stage.expect_min = float(expect.get(stage.name, stage.expect_min))
        stages.append(stage)
        return stage

    # Object pools: the committed catalogue, or one generated per style (train and val split).
    objs = doc.get("objects") or {}
    catalogues = {}
    for split, cat_key, per_key in (("train", "catalogue", "per_style"), ("val", "val_catalogue", "val_per_style")):
        if objs.get(per_key):
            out = work / f"objects_{split}_{objs[per_key]}"
            add(Stage(f"objects-{split}", [py, "-m", "scenegen.library", "catalogue", "--per-style",
                                           str(objs[per_key]), "--out", str(out)], out))
            catalogues[split] = out / "catalogue.json"
        else:
            catalogues[split] = resolve(objs.get(cat_key) or objs.get("catalogue") or "assets/objects/catalogue.json")

    data = doc["data"]
    workers = str(int(data.get("workers", 1)))
    crops = data.get("train_mode", "frames") == "crops"
    datasets, segment_roots = {}, {}

    def render(cls: str, name: str, folder: str, split: str, count: int, seed: int, mode: list[str]) -> Path:
        out = work / "datasets" / folder
        size = count if split == "train" else 5 * count  # --size N: N train images, N/5 val images
        cmd = [py, "-m", "scenegen.dataset", "render", "--class", cls, "--size", str(size), "--split", split,
               "--out", str(out), "--workers", workers, "--merge", "--set", f"seed={seed}",
               "--set", f"objects.catalogue={catalogues[split]}", *_sets(data.get("set")),
               *_sets(data[cls].get("set")), *mode]
        after = [f"objects-{split}"] if objs.get("per_style" if split == "train" else "val_per_style") else []
        add(Stage(name, cmd, out, after=after))
        return out

    for cls in CLASSES:
        d = data.get(cls)
        if d is None:
            continue

        # In crop mode only the keypoint training set is rendered as crops: the validation set stays
        # whole frames (the cards' figures compare with frame-trained rounds, and the segmenter
        # validates on it), and the segmenter gets a whole-frame training set of its own.
        root = render(cls, f"data-{cls}-train", cls, "train", d["train_images"], d["seed"],
                      ["--set", "render.mode=crops"] if crops else [])
        val_root = render(cls, f"data-{cls}-val", f"{cls}_val", "val", d["val_images"], d.get("val_seed", d["seed"]), [])
        datasets[cls] = (root, val_root)
        if not crops:
            segment_roots[cls] = root
        elif doc.get("segment") is not None and d.get("segment_images"):
            segment_roots[cls] = render(cls, f"data-{cls}-frames", f"{cls}_frames", "train", d["segment_images"],
                                        d["seed"], ["--set", "render.mode=frames"])

    rec = data.get("recordings")
    rec_dir = None
    if rec:
        rec_dir = work / "recordings"
        cmd = [py, "-m", "scenegen.recording", "--out", str(rec_dir), "--count", str(int(rec["count"])),
               "--seed", str(int(rec["seed"])), "--frames", str(int(rec.get("frames", 3))),
               "--width", str(int(rec.get("width", 480))), "--height", str(int(rec.get("height", 360))),
               "--set", "objects.split=train", *_sets(rec.get("set"))]
        add(Stage("data-recordings", cmd, rec_dir))

    runs = work / "runs"
    train = doc["train"]
    ckpts = {}
    for cls, (root, val_root) in datasets.items():
        t = train.get(cls) or {}
        init = _init(t.get("init_from"), base_zoo, f"keypoints_{cls}")
        cmd = [*_launcher(train), "-m", "training.train", "--config", str(resolve(train.get("config", "configs/train.yaml"))),
               "--set", f"data.cls={cls}", "--set", f"name={cls}", "--set", f"output.dir={runs}",
               "--set", f"data.root={root}", "--set", f"data.val_root={val_root}",
               "--set", f"model.init_from={init if init else 'null'}", *_sets(train.get("set")), *_sets(t.get("set"))]
        run = runs / cls
        add(Stage(f"train-{cls}", cmd, run, "--resume", run / "last.pt",
                  after=[f"data-{cls}-train", f"data-{cls}-val"]))
        ckpts[cls] = {"checkpoint": run / "last.pt"}
        q = doc.get("qat") or {}
        if q.get(cls) is not None:
            qcmd = [*_launcher(q), "-m", "training.train", "--config", str(resolve(q.get("config", "configs/train_qat.yaml"))),
                    "--set", f"data.cls={cls}", "--set", f"name={cls}_qat", "--set", f"output.dir={runs}",
                    "--set", f"data.root={root}", "--set", f"data.val_root={val_root}",
                    "--set", f"model.init_from={run / 'last.pt'}", *_sets(train.get("set")), *_sets(t.get("set")),
                    *_sets(q.get("set")), *_sets((q.get(cls) or {}).get("set"))]
            qrun = runs / f"{cls}_qat"
            add(Stage(f"qat-{cls}", qcmd, qrun, "--resume", qrun / "last.pt",
                      after=[f"train-{cls}"]))
            ckpts[cls]["qat_checkpoint"] = qrun / "last.pt"

    seg = doc.get("segment")
    seg_ckpt = None
    if seg is not None:
        sets = [{"root": str(r), "cls": c, "train_split": "train", "val_split": None} for c, r in segment_roots.items()]
        sets += [{"root": str(v), "cls": c, "train_split": None, "val_split": "val"} for c, (_, v) in datasets.items()]
        if rec_dir is not None:
            sets.append({"root": str(rec_dir), "format": "behave", "train_split": "all", "val_split": None})
        init = _init(seg.get("init_from"), base_zoo, "segmentation")
        cmd = [*_launcher(seg), "-m", "training.segmentation", "train", "--config",
               str(resolve(seg.get("config", "configs/segment.yaml"))), "--set", "name=segmentation",
               "--set", f"output.dir={runs}", "--set", f"data.sets={json.dumps(sets)}",
               "--set", f"model.init_from={init if init else 'null'}", *_sets(seg.get("set"))]
        srun = runs / "segmentation"
        add(Stage("segment", cmd, srun, "--resume", srun / "last.pt",
                  after=[s.name for s in stages if s.name.startswith("data-")]))
        seg_ckpt = srun / "last.pt"

    turns = {}
    for cls, t in ((doc.get("turn") or {}).items()):
        if t is None or cls not in datasets:
            continue
        root, val_root = datasets[cls]
        init = t.get("init_from", "train")
        init_path = str(ckpts[cls]["checkpoint"]) if init == "train" else _init(init, base_zoo, f"keypoints_{cls}")
        trun = runs / f"turn_{cls}"
        cmd = [py, "-m", "training.orientation", "train", "--class", cls, "--train", str(root), "--val", str(val_root),
               "--out", str(trun), "--steps", str(int(t.get("steps", 1200))),
               "--batch-size", str(int(t.get("batch_size", 64))), "--lr", str(float(t.get("lr", 1e-3))),
               "--eval-every", str(int(t.get("eval_every", 400)))]
        cmd += ["--init-from", init_path] if init_path else []
        add(Stage(f"turn-{cls}", cmd, trun, after=[f"train-{cls}"]))
        turns[cls] = trun / "last.pt"

    ex = doc["export"]
    cmd = [py, "-m", "export.zoo", "--config", str(resolve(ex.get("config", "configs/export.yaml"))),
           "--set", f"out={zoo}", "--set", f"recipe.name={doc['name']}",
           "--set", f"recipe.file={Path(doc['_path']).relative_to(REPO_ROOT) if Path(doc['_path']).is_relative_to(REPO_ROOT) else doc['_path']}",
           "--set", f"recipe.sha256={doc['_sha256']}", "--set", f"recipe.provenance={work / 'provenance.json'}"]
    for cls in CLASSES:
        if cls not in ckpts:
            cmd += ["--set", f"classes.{cls}=null"]
            continue
        cmd += ["--set", f"classes.{cls}.checkpoint={ckpts[cls]['checkpoint']}",
                "--set", f"classes.{cls}.qat_checkpoint={ckpts[cls].get('qat_checkpoint') or 'null'}",
                "--set", f"classes.{cls}.turn_checkpoint={turns.get(cls) or 'null'}"]
    cmd += ["--set", f"segmentation.checkpoint={seg_ckpt or 'null'}", *_sets(ex.get("set"))]
    add(Stage("export", cmd, zoo, after=[s.name for s in stages]))
    return stages
