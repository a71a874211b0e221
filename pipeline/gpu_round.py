"""A GPU round: fresh keypoint data rendered on the GPU (Cycles OptiX or CUDA), both keypoint
networks fine-tuned from the published checkpoints (float, then quantization-aware), and the new
checkpoints with their logs in one folder, all inside one time budget.

    python -m pipeline gpu-round --out DIR [--minutes 9] [--seed N] [--base-zoo DIR] [--work DIR]
    python -m pipeline gpu-round --out DIR --cpu --tiny     # the CPU smoke path, a few minutes

The stages are those of the recipe configs/recipes/gpu.yaml (`--tiny`: gpu_tiny.yaml) up to the
quantization-aware copies, run by the recipe runner class by class (chair's data and networks
first, then table's), so a round cut by its budget still brings whole networks back. Each stage
gets the time that is left; one still running at the deadline is stopped and stays resumable:
the same command on the same work folder continues it. The export (ONNX, gate, cards) is not
part of the round: it runs from the round's checkpoints afterwards (docs/recipes.md).

DIR receives at most six files: keypoints_<class>.pt and keypoints_<class>_qat.pt (without
optimizer state: what the next fine-tune and the export start from), logs.tar.gz (stage logs and
markers, every run's config.yaml and log.jsonl, the datasets' configs, provenance.json) and
round.json (device, budget, each stage's state and wall time, each checkpoint's step, SHA-256
and validation figures).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

from edgemap.fileio import atomic_write_text
from pipeline.recipe import CLASSES, RecipeError, Stage, build_stages, load_recipe, resolve
from pipeline.run import OUT_OF_TIME, digests, run_stages, states, write_provenance

COLLECT_RESERVE_S = 60.0  # kept back from the stages for stripping checkpoints and packing logs
CUT = 3  # exit code: the budget ran out before every stage was done (the output is still written)
STAGE_KINDS = ("data", "train", "qat")


def gpu_name() -> str | None:
    """The first NVIDIA GPU as `nvidia-smi -L` names it, None when there is none."""
    try:
        out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return None
    lines = [line for line in out.stdout.splitlines() if line.startswith("GPU")]
    return lines[0] if out.returncode == 0 and lines else None


def round_recipe(tiny: bool, cpu: bool, seed: int | None, work: str | None) -> dict:
    """The round's recipe: gpu or gpu_tiny, rendering on the CPU with --cpu, the training data
    drawn from other scene seeds with --seed (a new round renders new images)."""
    doc = load_recipe("gpu_tiny" if tiny else "gpu")
    data = doc["data"]
    if cpu:
        data["set"] = [s for s in data.get("set") or [] if not s.startswith("render.device=")] + ["render.device=CPU"]
    if seed is not None:
        for cls in CLASSES:
            if data.get(cls):
                data[cls].setdefault("val_seed", data[cls]["seed"])  # the validation scenes stay the recipe's
                data[cls]["seed"] = int(seed)
    if work:
        doc["work"] = work
    return doc


def round_stages(doc: dict, base_zoo: Path | None) -> list[Stage]:
    """The recipe's data, training and quantization-aware stages, class by class."""
    work = resolve(doc["work"])
    stages = [s for s in build_stages(doc, work / "zoo", base_zoo)
              if s.name.split("-")[0] in STAGE_KINDS and s.name.split("-")[1] in CLASSES]

    def key(st: Stage) -> tuple[int, int]:
        kind, cls = st.name.split("-")[:2]
        return CLASSES.index(cls), STAGE_KINDS.index(kind)

    return sorted(stages, key=key)  # stable: a class's train data before its val data


def last_val(run: Path) -> dict | None:
    """The last validation record of a run's log.jsonl (OKS AP and friends at its last step)."""
    try:
        lines = (run / "log.jsonl").read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("kind") == "val":
            return {k: rec.get(k) for k in ("step", "AP", "AP50", "AP75", "PCK@0.05", "mean_px_error")}
    return None


def last_step(run: Path) -> int | None:
    try:
        lines = (run / "log.jsonl").read_text().splitlines()
    except OSError:
        return None
    steps = []
    for line in lines:
        try:
            steps.append(int(json.loads(line)["step"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue
    return max(steps) if steps else None


def collect_checkpoints(work: Path, out: Path) -> dict:
    """Each run's last.pt into `out` without optimizer state (export.provenance
    publish-checkpoint, one process for all: the pipeline imports no torch)."""
    pairs = []
    for cls in CLASSES:
        for run_name, stem in ((cls, f"keypoints_{cls}"), (f"{cls}_qat", f"keypoints_{cls}_qat")):
            run = work / "runs" / run_name
            if (run / "last.pt").is_file():
                pairs.append((run, out / f"{stem}.pt"))
    if not pairs:
        return {}
    cmd = [sys.executable, "-m", "export.provenance", "publish-checkpoint"]
    cmd += [str(p) for run, dest in pairs for p in (run / "last.pt", dest)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        print(f"gpu-round: publishing the checkpoints failed: {done.stderr.strip()}", file=sys.stderr)
    digests_out = done.stdout.split()
    found = {}
    for (run, dest), sha in zip(pairs, digests_out + [None] * len(pairs)):
        found[dest.name] = {"sha256": sha, "run": str(run), "logged_step": last_step(run),
                            "validation": last_val(run)}
    return found


def pack_logs(work: Path, out: Path) -> Path:
    """logs.tar.gz: what says how the round went, without the images and checkpoints."""
    patterns = ("stages/*", "logs/*.log", "runs/*/log.jsonl", "runs/*/config.yaml", "datasets/*/config_*.yaml",
                "provenance.json")
    dest = out / "logs.tar.gz"
    tmp = dest.with_name(f".{dest.name}.tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        for pattern in patterns:
            for path in sorted(work.glob(pattern)):
                if path.is_file():
                    tar.add(path, arcname=str(path.relative_to(work)))
    os.replace(tmp, dest)
    return dest


def stage_table(stages: list[Stage], markers: Path) -> dict:
    state = states(stages, markers)
    rows = {}
    for st in stages:
        rec = {"state": state[st.name]}
        try:
            rec["wall_min"] = json.loads((markers / f"{st.name}.done").read_text()).get("wall_min")
        except (OSError, json.JSONDecodeError):
            pass
        rows[st.name] = rec
    return rows


def run_round(out: Path, minutes: float, tiny: bool = False, cpu: bool = False, seed: int | None = None,
              base_zoo: Path | None = None, work: str | None = None) -> int:
    t0 = time.monotonic()
    device = "CPU" if cpu else gpu_name()
    if device is None:
        print("gpu-round: no NVIDIA GPU found (`nvidia-smi -L` lists none); --cpu runs the same round on the CPU",
              file=sys.stderr)
        return 2
    if cpu:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""  # the trainers too stay on the CPU
    doc = round_recipe(tiny, cpu, seed, work)
    work_dir = resolve(doc["work"])
    stages = round_stages(doc, base_zoo)
    markers = work_dir / "stages"
    deadline = t0 + 60.0 * minutes - COLLECT_RESERVE_S
    print(f"gpu-round: recipe {doc['name']} on {device}, {len(stages)} stages, {minutes:g} min budget, "
          f"work folder {work_dir}, output {out}", flush=True)
    code = run_stages(stages, markers, lambda: write_provenance(work_dir, doc, markers), deadline=deadline,
                      log_dir=work_dir / "logs")
    out.mkdir(parents=True, exist_ok=True)
    checkpoints = collect_checkpoints(work_dir, out)
    pack_logs(work_dir, out)
    complete = code == 0
    summary = {"recipe": doc["name"], "recipe_file": doc["_path"], "device": device, "budget_min": minutes,
               "wall_min": round((time.monotonic() - t0) / 60, 2), "complete": complete,
               "exit": "done" if complete else "out of time" if code == OUT_OF_TIME else f"stage failed ({code})",
               "stage_digests": digests(stages), "stages": stage_table(stages, markers), "checkpoints": checkpoints,
               "work": str(work_dir)}
    atomic_write_text(out / "round.json", json.dumps(summary, indent=1) + "\n")
    print(f"gpu-round: {summary['exit']} after {summary['wall_min']} min; {len(checkpoints)} checkpoints, "
          f"logs.tar.gz and round.json in {out}" + ("" if complete else "; the same command resumes the round"))
    return 0 if complete else CUT if code == OUT_OF_TIME else code


def add_parser(sub) -> None:
    g = sub.add_parser("gpu-round", help="render on the GPU, fine-tune the keypoint networks from the published "
                                         "checkpoints, bring checkpoints and logs back within a time budget")
    g.add_argument("--out", required=True, help="folder for the checkpoints, logs.tar.gz and round.json")
    g.add_argument("--minutes", type=float, default=9.0, help="the whole round's budget (default 9)")
    g.add_argument("--cpu", action="store_true", help="render and train on the CPU (no GPU needed)")
    g.add_argument("--tiny", action="store_true", help="the tiny recipe (gpu_tiny): a smoke test in minutes")
    g.add_argument("--seed", type=int, default=None, help="scene seed of the training data (default: the recipe's)")
    g.add_argument("--base-zoo", default=None, help="the zoo whose checkpoints the networks start from (assets/zoo)")
    g.add_argument("--work", default=None, help="work folder (default: the recipe's, cache/recipes/gpu)")


def main(args) -> int:
    try:
        return run_round(resolve(args.out), args.minutes, args.tiny, args.cpu, args.seed,
                         resolve(args.base_zoo) if args.base_zoo else None, args.work)
    except RecipeError as e:
        print(f"pipeline gpu-round: error: {e}", file=sys.stderr)
        return 2
