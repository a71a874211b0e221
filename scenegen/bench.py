"""Seconds per image of the dataset generator, and its overhead over bare Cycles.

    python -m scenegen.bench [--scenes 1] [--set render.samples=16 ...]

Renders whole scenes through the same path as `scenegen.dataset render` (sample the scene,
build it in Blender, render every camera of every frame, read the layers back, label, write
files) and reports the wall time per image next to the time spent inside
`bpy.ops.render.render` for the same frames. Overhead = (total - Cycles) / Cycles.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from edgemap.config import add_config_args, load_config
from scenegen import dataset


def bench(cfg: dict, cls: str, scenes: int, out: Path) -> dict:
    dataset._init_worker(cfg["render"])
    renderer = dataset._WORKER["renderer"]
    folders = dataset.object_folders(cfg, cls, "train")
    t0 = time.perf_counter()
    images = 0
    for s in range(scenes):
        job = dict(cfg=cfg, out=str(out), split="train", index=s, seed=dataset.scene_seed(cfg, "train", s),
                   folders=folders, cls=cls, part=str(out / "parts" / "bench"))
        images += dataset.render_scene(job)["images"]
    total = time.perf_counter() - t0
    cycles = renderer.cycles_seconds
    return {"images": images, "s_per_image": total / images, "cycles_s_per_image": cycles / images,
            "overhead": (total - cycles) / cycles}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scenegen.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--class", dest="cls", default="chair")
    p.add_argument("--scenes", type=int, default=1)
    add_config_args(p, "dataset.yaml")
    args = p.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    with tempfile.TemporaryDirectory(prefix="scenegen_bench_") as tmp:
        r = bench(cfg, args.cls, args.scenes, Path(tmp))
    sc, rc = cfg["scene"], cfg["render"]
    print(f"{sc['width']}x{sc['height']}, {rc['samples']} samples, denoiser {rc['denoiser']}, "
          f"{rc['max_bounces']} bounces: {r['images']} images, {r['s_per_image']:.2f} s per image, "
          f"Cycles alone {r['cycles_s_per_image']:.2f} s, generator overhead {100 * r['overhead']:.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
