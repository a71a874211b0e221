"""The dataset generator's cost: useful crops per core-hour for whole frames and the crop mode
side by side, seconds per image, and the overhead over bare Cycles.

    python -m scenegen.bench [--scenes 1] [--modes frames crops] [--crop-max-zoom 1] [--json OUT] [--set ...]

Renders the same scenes (the train split's first seeds) once per render mode through the path
of `scenegen.dataset render` (sample the scene, build it in Blender, render, read the layers
back, label, write files), with one render thread unless render.threads says otherwise.

A useful crop is an annotation the keypoint trainer keeps as a training sample
(scenegen.coco.useful with configs/train.yaml's data.min_keypoints and data.min_box_px): at
least that many keypoints with v > 0 and a box at least that many pixels wide and tall in its
image. Core-hours are the process's CPU time (time.process_time: every thread of Blender
included) from sampling the first scene to writing the last labels. "Input px per image px" is
the median over the useful crops of the network input's height over the height of the region
the trainer crops (box times crop.padding, at the input's aspect): above 1 the crop is
upsampled, and blurrier than the network's resolution.

Overhead = (wall time - time inside bpy.ops.render.render) / time inside it.
"""
from __future__ import annotations

import argparse
import copy
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from edgemap.config import REPO_ROOT, add_config_args, load_config
from edgemap.fileio import atomic_write_text
from edgemap.topdown import box_center_size
from scenegen import coco, dataset


class _Crop:
    """What box_center_size needs of the trainer's crop: aspect ratio and padding."""

    def __init__(self, width: int, height: int, padding: float):
        self.aspect_ratio, self.padding = width / height, padding


def train_rule(train_cfg: dict) -> dict:
    """The trainer's sample rule and crop (configs/train.yaml) the benchmark counts by."""
    d, m = train_cfg["data"], train_cfg["model"]
    return {"min_keypoints": int(d.get("min_keypoints", 1)), "min_box_px": float(d.get("min_box_px", 2.0)),
            "input": [int(m["input_width"]), int(m["input_height"])], "padding": float(train_cfg["crop"]["padding"])}


def bench_mode(cfg: dict, mode: str, cls: str, scenes: int, out: Path, rule: dict, max_zoom="config") -> dict:
    cfg = copy.deepcopy(cfg)
    cfg["render"]["mode"] = mode
    label = mode
    if max_zoom != "config":
        cfg["crops"]["max_zoom"] = max_zoom
        label = f"crops z<={max_zoom:g}"
    out = out / label.replace(" ", "_").replace("<=", "")
    if not cfg["render"].get("threads"):
        cfg["render"]["threads"] = 1
    dataset._init_worker(cfg["render"])
    renderer = dataset._WORKER["renderer"]
    folders = dataset.object_folders(cfg, cls, "train")
    part = out / "parts" / "bench"
    cpu0, t0 = time.process_time(), time.perf_counter()
    for s in range(scenes):
        job = dict(cfg=cfg, out=str(out), split="train", index=s, seed=dataset.scene_seed(cfg, "train", s),
                   folders=folders, cls=cls, part=str(part))
        dataset.render_scene(job)
    cpu, total = time.process_time() - cpu0, time.perf_counter() - t0
    images, anns = [], []
    for f in sorted((part / "scenes").glob("*.json")):
        rec = json.loads(f.read_text())
        images += rec["images"]
        anns += rec["annotations"]
    return summarise(label, images, anns, cpu, total, renderer.cycles_seconds, rule)


def summarise(mode: str, images: list, anns: list, cpu: float, total: float, cycles: float, rule: dict) -> dict:
    used = [a for a in anns if coco.useful(a, rule["min_keypoints"], rule["min_box_px"])]
    crop = _Crop(*rule["input"], rule["padding"])
    scale = [rule["input"][1] / box_center_size(a["bbox"], crop)[1][1] for a in used]
    n = max(len(images), 1)
    return {"mode": mode, "images": len(images), "annotations": len(anns), "useful": len(used),
            "cpu_s": round(cpu, 2), "wall_s": round(total, 2),
            "cpu_s_per_image": round(cpu / n, 3), "s_per_image": round(total / n, 3),
            "cycles_s_per_image": round(cycles / n, 3), "overhead": round((total - cycles) / max(cycles, 1e-9), 4),
            "useful_per_core_hour": round(3600 * len(used) / max(cpu, 1e-9), 1),
            "input_px_per_image_px": round(float(np.median(scale)), 2) if scale else None,
            "size": sorted({(i["width"], i["height"]) for i in images}),
            "mean_pixels_per_image": round(float(np.mean([i["width"] * i["height"] for i in images])), 0) if images else 0}


def report(results: list[dict], cfg: dict, rule: dict) -> str:
    sc, rc = cfg["scene"], cfg["render"]
    lines = [f"scenes {sc['width']}x{sc['height']}, {sc['frames']} frames, "
             f"{int(sc['cameras']['mounted']) + int(sc['cameras']['free'])} cameras; {rc['samples']} samples, "
             f"denoiser {rc['denoiser']}, {rc['max_bounces']} bounces, {rc.get('threads') or 1} render thread; "
             f"useful crop: >= {rule['min_keypoints']} keypoints, box >= {rule['min_box_px']:g} px "
             f"(configs/train.yaml), network input {rule['input'][0]}x{rule['input'][1]}",
             f"{'mode':<12}{'image':>9}{'images':>8}{'anns':>6}{'useful':>8}{'CPU s/img':>11}{'Cycles s/img':>14}"
             f"{'overhead':>10}{'useful/core-h':>15}{'input px/img px':>17}"]
    for r in results:
        size = "x".join(map(str, r["size"][0])) if len(r["size"]) == 1 else "varies"
        px = "-" if r["input_px_per_image_px"] is None else f"{r['input_px_per_image_px']:.2f}"
        lines.append(f"{r['mode']:<12}{size:>9}{r['images']:>8}{r['annotations']:>6}{r['useful']:>8}"
                     f"{r['cpu_s_per_image']:>11.2f}{r['cycles_s_per_image']:>14.2f}{100 * r['overhead']:>9.1f}%"
                     f"{r['useful_per_core_hour']:>15.0f}{px:>17}")
    base = next((r for r in results if r["mode"] == "frames"), None)
    if base and base["useful_per_core_hour"] > 0:
        lines += [f"{r['mode']} / frames: {r['useful_per_core_hour'] / base['useful_per_core_hour']:.2f}x useful crops "
                  f"per core-hour" for r in results if r is not base]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scenegen.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--class", dest="cls", default="chair")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--modes", nargs="+", choices=dataset.RENDER_MODES, default=list(dataset.RENDER_MODES))
    p.add_argument("--train-config", type=Path, default=REPO_ROOT / "configs" / "train.yaml",
                   help="the trainer's config whose sample rule and input size define a useful crop")
    p.add_argument("--crop-max-zoom", type=float, nargs="*", default=[],
                   help="also the crop mode with crops.max_zoom at each of these values (1: the cameras' own pixel density)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    add_config_args(p, "dataset.yaml")
    args = p.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    rule = train_rule(load_config(args.train_config))
    with tempfile.TemporaryDirectory(prefix="scenegen_bench_") as tmp:
        results = [bench_mode(cfg, m, args.cls, args.scenes, Path(tmp), rule) for m in args.modes]
        results += [bench_mode(cfg, "crops", args.cls, args.scenes, Path(tmp), rule, z) for z in args.crop_max_zoom]
    print(report(results, cfg, rule), flush=True)
    if args.json:
        atomic_write_text(args.json, json.dumps({"rule": rule, "scenes": args.scenes, "modes": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
