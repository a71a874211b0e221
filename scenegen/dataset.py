"""Keypoint dataset generator CLI: render, merge, validate.

    python -m scenegen.dataset render --class chair --size small --split both --shard 0/1 --out DIR [--ray [ADDRESS]]
    python -m scenegen.dataset merge --out DIR
    python -m scenegen.dataset validate --out DIR [--overlays 12] [--sheet PNG]
    python -m scenegen.dataset from-recordings --class chair --recordings DIR --out DIR [--split train]

Deterministic: scene s of a split uses seed `seed + s` (val: `seed + val_seed_offset + s`) and
renders `frames x cameras` images. Sharded: shard i/N takes scenes i, i+N, ... and keeps its
per-scene labels in DIR/parts/<split>/shard_i_of_N/. Resumable: a scene writes its image
layers, then its labels JSON, then a done marker, each atomically; a restart skips done scenes
and rewrites the files of a scene that was cut off, so nothing is lost or duplicated.
`--ray` renders the same scenes, with the same files, as one Ray task each.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import scenegen
from edgemap.config import add_config_args, load_config, save_config
from edgemap.fileio import atomic_write_bytes, atomic_write_text
from edgemap.objects import load_object
from edgemap.schema import CLASSES, class_schema
from scenegen import coco

SPLITS = ("train", "val")


# ---------------------------------------------------------------- object pool

def object_folders(cfg: dict, cls: str, split: str) -> list[str]:
    """Object folders of one class for a split: from the catalogue when it exists, else the
    configured folder list."""
    oc = cfg["objects"]
    cat = Path(oc.get("catalogue") or "")
    if oc.get("catalogue") and not cat.is_absolute():
        from edgemap.config import REPO_ROOT

        cat = REPO_ROOT / cat
    if oc.get("catalogue") and cat.is_file():
        folders = _from_catalogue(cat, cls, oc[f"{split}_split"])
    else:
        folders = [str(Path(f)) for f in oc.get("folders") or []]
    folders = [f for f in folders if load_object(f, check_mesh=False).cls == cls]
    if not folders:
        raise SystemExit(f"no {cls} objects for split {split!r}: catalogue {cat} "
                         f"{'exists' if cat.is_file() else 'missing'}, objects.folders={oc.get('folders')}")
    return folders


def _from_catalogue(path: Path, cls: str, split: str) -> list[str]:
    """Entries of assets/objects/catalogue.json: a list (or {"objects": list}) of
    {"folder" or "path", "class", "split"}; folders relative to the catalogue's folder."""
    doc = json.loads(path.read_text())
    entries = doc.get("objects", doc) if isinstance(doc, dict) else doc
    if not isinstance(entries, list):
        raise SystemExit(f"{path}: field 'objects' must be a list of object entries")
    out = []
    for i, e in enumerate(entries):
        folder = e.get("folder") or e.get("path")
        if folder is None or "split" not in e:
            raise SystemExit(f"{path}: objects[{i}] needs 'folder' and 'split'")
        if e.get("class", cls) == cls and e["split"] == split:
            out.append(str((path.parent / folder).resolve()))
    return out


# ---------------------------------------------------------------- scene jobs

RENDER_MODES = ("frames", "crops")


def render_mode(cfg: dict) -> str:
    """render.mode: frames (whole camera frames, the default) or crops (scenegen/crops.py)."""
    mode = str(cfg["render"].get("mode") or "frames")
    if mode not in RENDER_MODES:
        raise SystemExit(f"render.mode: {mode!r} is not one of {RENDER_MODES}")
    return mode


def plan(cfg: dict, size: str, split: str) -> tuple[int, int]:
    """(number of scenes, images per scene) for a split and a size name or number. In the crop
    mode a camera's frame gives one image per target in view, `crops.per_view` on average:
    the number of scenes follows from that estimate, the number of images from the scenes."""
    sc = cfg["scene"]
    views = int(sc["frames"]) * (int(sc["cameras"]["mounted"]) + int(sc["cameras"]["free"]))
    per_scene = views if render_mode(cfg) == "frames" else max(1, round(views * float(cfg["crops"]["per_view"])))
    if size in cfg["sizes"]:
        images = int(cfg["sizes"][size][split])
    else:
        try:
            n = int(size)
        except ValueError:
            raise SystemExit(f"--size: {size!r} is neither a number nor one of {sorted(cfg['sizes'])}") from None
        images = n if split == "train" else max(1, n // 5)
    return math.ceil(images / per_scene), per_scene


def scene_seed(cfg: dict, split: str, index: int) -> int:
    return int(cfg["seed"]) + (int(cfg["val_seed_offset"]) if split == "val" else 0) + index


def part_dir(out: Path, split: str, shard: tuple[int, int]) -> Path:
    return out / "parts" / split / f"shard_{shard[0]}_of_{shard[1]}"


def is_done(out: Path, split: str, index: int) -> bool:
    return any((out / "parts" / split).glob(f"*/scenes/{index:06d}.done"))


_WORKER: dict = {}  # per worker process: its own renderer and loaded objects


def _init_worker(render_cfg: dict) -> None:
    from scenegen.blender import BlenderRenderer, RenderSettings

    settings = RenderSettings.from_cfg(render_cfg)
    if render_cfg.get("persistent_data") is None:  # on where a built scene gives many small views
        settings.persistent_data = render_cfg.get("mode") == "crops"
    _WORKER["renderer"] = BlenderRenderer(settings)
    _WORKER["models"] = {}


def render_scene(job: dict) -> dict:
    """Sample, render, label and write one scene. Runs inside a worker process."""
    from scenegen.crops import crop_views
    from scenegen.scene import sample_scene

    cfg = job["cfg"]
    models = _WORKER["models"]
    for f in job["folders"]:
        if f not in models:
            models[f] = load_object(f)
    rng = np.random.default_rng(job["seed"])
    scene = sample_scene(rng, cfg["scene"], [models[f] for f in job["folders"]], job["seed"], job["cls"])
    t0 = time.perf_counter()
    images, anns, render_s = [], [], 0.0
    crops = render_mode(cfg) == "crops"
    for frame in range(scene.num_frames):
        for cam in range(len(scene.cameras)):
            for view in crop_views(scene, frame, cam, models, cfg["crops"]) if crops else [None]:
                image, labels, seconds = _render_image(job, scene, models, frame, cam, view)
                images.append(image)
                anns += labels
                render_s += seconds
    split = job["split"]
    pdir = Path(job["part"]) / "scenes"
    record = {"scene_index": job["index"], "seed": job["seed"], "split": split, "images": images,
              "annotations": anns, "scene": scene.to_dict(),
              "seconds": {"total": time.perf_counter() - t0, "render": render_s}}
    atomic_write_text(pdir / f"{job['index']:06d}.json", json.dumps(record))
    atomic_write_text(pdir / f"{job['index']:06d}.done", "")
    return {"index": job["index"], "images": len(images), "annotations": len(anns), **record["seconds"]}


def _render_image(job: dict, scene, models: dict, frame: int, cam: int, view: dict | None) -> tuple[dict, list, float]:
    """Render one image (a whole camera frame, or a crop mode `view` of it), write its layers;
    (its images[] entry, its annotations, seconds inside the renderer)."""
    from scenegen.crops import max_views, view_slot
    from scenegen.labels import label_image

    cfg, out, split = job["cfg"], Path(job["out"]), job["split"]
    F, C, c = scene.num_frames, len(scene.cameras), scene.cameras[cam]
    t = time.perf_counter()
    if view is None:
        layers = _WORKER["renderer"].render(scene, frame, cam)
        iid, w, h = coco.image_id(job["index"], frame, cam, F, C), c.width, c.height
    else:
        w, h = view["width"], view["height"]
        layers = _WORKER["renderer"].render_view(scene, frame, cam, view["K"], w, h)
        iid = coco.crop_image_id(job["index"], frame, cam, view_slot(view["instance_id"]), F, C, max_views(cfg["scene"]))
    seconds = time.perf_counter() - t
    coco.write_layers(out, split, iid, layers)
    image = coco.image_entry(iid, split, w, h, layers["K"], layers["T_world_cam"], job["seed"], job["index"], frame,
                             cam, c.sensor, crop=view, static_labels=True)  # crops render the same ids
    anns = label_image(scene, frame, cam, layers, models, cfg["labels"], only=None if view is None else view["instance_id"])
    for a in anns:
        a.update(id=coco.annotation_id(iid, a["instance_id"]), image_id=iid)
    return image, anns, seconds


def cmd_render(args, cfg: dict) -> int:
    out = Path(args.out)
    i, n = (int(x) for x in args.shard.split("/"))
    if not 0 <= i < n:
        raise SystemExit(f"--shard {args.shard}: expected i/N with 0 <= i < N")
    save_config(cfg, out, f"config_{args.split}_shard_{i}_of_{n}.yaml")
    splits = SPLITS if args.split == "both" else (args.split,)
    jobs = []
    for split in splits:
        folders = object_folders(cfg, args.cls, split)
        scenes, _ = plan(cfg, args.size, split)
        for s in range(i, scenes, n):
            if not is_done(out, split, s):
                jobs.append(dict(cfg=cfg, out=str(out), split=split, index=s, seed=scene_seed(cfg, split, s),
                                 folders=folders, cls=args.cls, part=str(part_dir(out, split, (i, n)))))
    total = sum(math.ceil(plan(cfg, args.size, sp)[0] / n) for sp in splits)
    workers = max(1, int(args.workers))
    rcfg = dict(cfg["render"])
    if args.ray is not None:
        rcfg["threads"] = int(rcfg.get("threads") or 1)  # each Ray task reserves this many cores
    elif not rcfg.get("threads"):
        rcfg["threads"] = max(1, (os.cpu_count() or 1) // workers)
    bar = tqdm(total=total, initial=total - len(jobs), unit="scene", desc=f"render {args.cls} shard {i}/{n}")
    stats = []
    if args.ray is not None:
        stats = render_on_ray(jobs, rcfg, args.ray, workers, bar)
    elif workers == 1:
        _init_worker(rcfg)
        for job in jobs:
            stats.append(render_scene(job))
            bar.update()
    else:
        # spawn: each worker imports its own bpy; maxtasksperchild keeps memory flat.
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(rcfg,), maxtasksperchild=4) as pool:
            for st in pool.imap_unordered(render_scene, jobs):
                stats.append(st)
                bar.update()
    bar.close()
    imgs = sum(s["images"] for s in stats)
    if stats and not imgs:
        print(f"rendered {len(stats)} scenes and no images: no target in any camera's view (crops.min_frame_px)")
    elif stats:
        print(f"rendered {len(stats)} scenes, {imgs} images, {sum(s['annotations'] for s in stats)} annotations; "
              f"{sum(s['total'] for s in stats) / imgs:.2f} s per image in the workers "
              f"(Cycles alone {sum(s['render'] for s in stats) / imgs:.2f} s)")
    return 0


def _ray_scene(job: dict, render_cfg: dict) -> dict:
    """One scene as a Ray task: the worker process keeps its renderer between tasks, as a
    pool worker does."""
    if "renderer" not in _WORKER:
        _init_worker(render_cfg)
    return render_scene(job)


def render_on_ray(jobs: list[dict], render_cfg: dict, address: str, workers: int, bar) -> list[dict]:
    """The scenes as Ray tasks, one per scene, each reserving render.threads cores; returns their
    stats as they finish. address "" starts a local Ray instance with `workers` CPUs (unless this
    process has one already); otherwise ray.init(address) joins that cluster ("auto": the one this
    machine belongs to). Every worker writes into the same dataset folder, so a cluster needs it
    on a shared file system. A task that dies (a node lost, Blender killed) is retried; a scene
    finished before an interruption is skipped when the command runs again, as for the local pool."""
    import ray

    if not ray.is_initialized():
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=workers, include_dashboard=False)
    # max_calls: a worker process exits after 4 scenes and Ray starts a fresh one, which keeps
    # Blender's memory flat (the local pool's maxtasksperchild).
    task = ray.remote(num_cpus=int(render_cfg["threads"]), max_retries=3, max_calls=4)(_ray_scene)
    cfg_ref = ray.put(render_cfg)
    pending = {task.remote(job, cfg_ref): job["index"] for job in jobs}
    stats = []
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        index = pending.pop(done[0])
        try:
            stats.append(ray.get(done[0]))
        except ray.exceptions.RayError as e:
            raise SystemExit(f"render on Ray: scene {index} failed after retries ({e}); the finished scenes are "
                             f"kept, run the same command again to render the rest") from None
        bar.update()
    return stats


# ---------------------------------------------------------------- merge

def cmd_merge(args, cfg: dict) -> int:
    out = Path(args.out)
    for split in SPLITS:
        files = sorted((out / "parts" / split).glob("*/scenes/*.json"))
        if not files:
            continue
        seen, images, anns = set(), [], []
        for f in files:
            if not f.with_suffix(".done").exists():
                continue
            rec = json.loads(f.read_text())
            if rec["scene_index"] in seen:  # a scene rendered by two shard layouts: keep one
                continue
            seen.add(rec["scene_index"])
            images += rec["images"]
            anns += rec["annotations"]
            args.cls = _scene_class(f, rec, args.cls)
        images.sort(key=lambda e: e["id"])
        anns.sort(key=lambda a: a["id"])
        info = {"description": f"edgemap synthetic {args.cls} keypoints ({split})", "generator": "scenegen",
                "generator_version": scenegen.__version__,
                "seed": int(cfg["seed"]), "scenes": len(seen), "split": split}
        path = coco.write_annotations(coco.annotations_path(out, split), args.cls, images, anns, info)
        print(f"{path}: {len(images)} images, {len(anns)} annotations from {len(seen)} scenes")
    return 0


def _scene_class(path: Path, rec: dict, expected: str | None) -> str | None:
    """The class of a rendered scene's annotations; a DatasetError naming the file when it is
    not `expected` (the --class given, or the class of the scenes merged before it)."""
    names = {c: class_schema(c).category_id for c in CLASSES}
    found = {c for c, cid in names.items() for a in rec["annotations"] if a["category_id"] == cid}
    if len(found) > 1 or (expected and found and found != {expected}):
        raise coco.DatasetError(f"{path}: field 'annotations[].category_id': class {sorted(found)}, "
                                f"expected {expected!r} (--class, or the scenes merged before)")
    return next(iter(found)) if found else expected


# ---------------------------------------------------------------- validate

def check_annotation(a: dict, img: dict, mask: np.ndarray, depth: np.ndarray | None, model, lab_cfg: dict) -> list[str]:
    """Problems found in one annotation (empty list: all good)."""
    from edgemap.geometry import transform_points
    from scenegen.labels import depth_tolerance

    errs = []
    K = np.asarray(img["K"], float)
    kps = np.asarray(a["keypoints"], float).reshape(-1, 3)
    v = kps[:, 2].astype(int)
    kp3 = np.asarray(a["keypoints_3d"], float).reshape(-1, 3)
    if a["num_keypoints"] != int((v > 0).sum()):
        errs.append(f"num_keypoints {a['num_keypoints']} != {int((v > 0).sum())} labelled")
    x, y, w, h = a["bbox"]
    if x < 0 or y < 0 or x + w > img["width"] or y + h > img["height"] or w <= 0 or h <= 0:
        errs.append(f"bbox {a['bbox']} outside the image")
    own = mask == a["instance_id"]
    if int(own.sum()) != int(a["area"]):
        errs.append(f"area {a['area']} != {int(own.sum())} mask pixels")
    uv = kp3[:, :2] / kp3[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    if np.any(np.abs(uv[v > 0] - kps[v > 0, :2]) > 0.01):
        errs.append("keypoints_3d do not project onto the 2D keypoints")
    if np.any(kps[v == 0, :2] != 0):
        errs.append("a v=0 keypoint has non-zero x, y")
    posed = transform_points(coco.pose_matrix(a["T_cam_object"]), model.keypoints)
    if np.abs(posed - kp3).max() > 0.02:
        errs.append(f"T_cam_object puts the keypoints {np.abs(posed - kp3).max() * 100:.1f} cm from keypoints_3d")
    r = int(lab_cfg["mask_radius_px"])
    tol = depth_tolerance(kp3[:, 2], K[0, 0], lab_cfg)
    for i in np.nonzero(v == 2)[0]:
        c, rr = int(round(kps[i, 0])), int(round(kps[i, 1]))
        sl = np.s_[max(rr - r, 0):rr + r + 1, max(c - r, 0):c + r + 1]
        o = own[sl]
        if not o.any():
            errs.append(f"v=2 keypoint {i} is not on its own mask")
        # Depth PNG is quantised to mm; the object's surface near the keypoint must be close
        # (not checked on sensor-noised depth: images from recordings).
        elif depth is not None and np.min(np.abs(depth[sl][o] - kp3[i, 2])) > tol[i] + 0.002:
            errs.append(f"v=2 keypoint {i}: depth {kp3[i, 2]:.3f} m far from the rendered surface")
    return errs


def draw_overlay(rgb: np.ndarray, mask: np.ndarray, anns: list[dict], cls: str) -> np.ndarray:
    """BGR picture: tinted masks, boxes, skeleton, keypoints (green v=2, orange v=1)."""
    import cv2

    img = rgb[..., ::-1].copy()
    sk = class_schema(cls).skeleton
    palette = np.random.default_rng(0).integers(60, 255, (64, 3))
    for j, a in enumerate(anns):
        col = tuple(int(c) for c in palette[j % 64])
        m = mask == a["instance_id"]
        img[m] = (0.55 * img[m] + 0.45 * np.array(col)).astype(np.uint8)
        x, y, w, h = (int(round(t)) for t in a["bbox"])
        cv2.rectangle(img, (x, y), (x + w - 1, y + h - 1), col, 1)
        kps = np.asarray(a["keypoints"], float).reshape(-1, 3)
        for p, q in sk:
            if kps[p, 2] > 0 and kps[q, 2] > 0:
                cv2.line(img, tuple(int(t) for t in kps[p, :2]), tuple(int(t) for t in kps[q, :2]), col, 1, cv2.LINE_AA)
        for k, (u, vv, flag) in enumerate(kps):
            if flag > 0:
                c = (0, 220, 0) if flag == 2 else (0, 140, 255)
                cv2.circle(img, (int(u), int(vv)), 3, c, -1, cv2.LINE_AA)
                cv2.putText(img, str(k), (int(u) + 3, int(vv) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, c, 1)
    return img


def write_sheet(path: Path, out: Path, split: str, images: list[dict], by_img: dict, cls: str, columns: int = 6) -> Path:
    """A contact sheet: the overlays of `images` in a grid, each cell the size of the largest."""
    import cv2

    pics = [draw_overlay(coco.read_rgb(out, split, i["id"]), coco.read_mask(out, split, i["id"]),
                         by_img.get(i["id"], []), cls) for i in images]
    if not pics:
        raise SystemExit(f"--sheet {path}: no {split} images in {out}")
    h, w = max(p.shape[0] for p in pics), max(p.shape[1] for p in pics)
    rows = -(-len(pics) // columns)
    sheet = np.full((rows * h, min(columns, len(pics)) * w, 3), 255, np.uint8)
    for k, p in enumerate(pics):
        r, c = divmod(k, columns)
        sheet[r * h:r * h + p.shape[0], c * w:c * w + p.shape[1]] = p
    return atomic_write_bytes(path, coco.encode(Path(path).suffix or ".png", sheet))


def cmd_validate(args, cfg: dict) -> int:
    import cv2
    from pycocotools.coco import COCO

    out = Path(args.out)
    bad = 0
    rng = np.random.default_rng(int(cfg["seed"]))
    for split in SPLITS:
        path = coco.annotations_path(out, split)
        if not path.exists():
            continue
        api = COCO(str(path))  # must load in the reference API
        doc = coco.load_annotations(path)
        models = {}
        by_img: dict[int, list] = {}
        for a in doc["annotations"]:
            by_img.setdefault(a["image_id"], []).append(a)
        for img in tqdm(doc["images"], desc=f"validate {split}", unit="image"):
            mask = coco.read_mask(out, split, img["id"])
            depth = coco.read_depth(out, split, img["id"])
            for a in by_img.get(img["id"], []):
                f = a["object_folder"]
                if f not in models:
                    models[f] = load_object(f)
                for e in check_annotation(a, img, mask, None if img.get("depth_noise") else depth, models[f],
                                          cfg["labels"]):
                    bad += 1
                    print(f"{split} image {img['id']} annotation {a['id']}: {e}")
        odir = out / "overlays"
        sample = rng.choice(len(doc["images"]), min(args.overlays, len(doc["images"])), replace=False)
        for k in sample:
            img = doc["images"][int(k)]
            pic = draw_overlay(coco.read_rgb(out, split, img["id"]), coco.read_mask(out, split, img["id"]),
                               by_img.get(img["id"], []), args.cls)
            odir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(odir / f"{split}_{coco.stem(img['id'])}.png"), pic)
        if args.sheet and split == "train":
            write_sheet(Path(args.sheet), out, split, doc["images"][:args.overlays], by_img, args.cls)
        kp = np.concatenate([np.asarray(a["keypoints"]).reshape(-1, 3)[:, 2] for a in doc["annotations"]] or [[]])
        print(f"{split}: {len(api.getImgIds())} images, {len(api.getAnnIds())} annotations, keypoint flags "
              f"v=2 {int((kp == 2).sum())}, v=1 {int((kp == 1).sum())}, v=0 {int((kp == 0).sum())}")
    print(f"validate: {bad} problems")
    return 1 if bad else 0


# ---------------------------------------------------------------- CLI

def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m scenegen.dataset", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("render", "merge", "validate", "from-recordings"))
    p.add_argument("--class", dest="cls", default=None, choices=CLASSES,
                   help="render: the class (default chair); merge: checked against the rendered scenes' class, "
                        "which it takes when not given")
    p.add_argument("--size", default="small", help="small | paper | number of train images")
    p.add_argument("--split", default="both", choices=("train", "val", "both"))
    p.add_argument("--shard", default="0/1", help="i/N: this process renders scenes i, i+N, ...")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--workers", type=int, default=1, help="worker processes, each with its own Blender")
    p.add_argument("--overlays", type=int, default=12, help="validate: overlay pictures per split")
    p.add_argument("--sheet", default=None, metavar="PNG",
                   help="validate: also a contact sheet of the first --overlays train images' overlays")
    p.add_argument("--merge", action="store_true", help="render: merge all parts when done")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="render: one Ray task per scene instead of the local pool; without ADDRESS on a local "
                        "Ray instance with --workers CPUs, with it on that cluster ('auto', 'ray://host:10001'); "
                        "each task reserves render.threads cores (default 1)")
    p.add_argument("--recordings", default=None,
                   help="from-recordings: a recording, or a folder of them (scenegen.recording_coco)")
    add_config_args(p, "dataset.yaml")
    return p


def main(argv=None) -> int:
    args = get_args_parser().parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    if args.command != "merge" and args.cls is None:
        args.cls = "chair"
    if args.command == "render":
        rc = cmd_render(args, cfg)
        return cmd_merge(args, cfg) if args.merge and rc == 0 else rc
    if args.command == "merge":
        return cmd_merge(args, cfg)
    if args.command == "from-recordings":
        from scenegen.recording_coco import convert

        if not args.recordings:
            raise SystemExit("from-recordings needs --recordings")
        convert(args.cls, Path(args.recordings), Path(args.out), "val" if args.split == "val" else "train", cfg["labels"])
        return 0
    return cmd_validate(args, cfg)


if __name__ == "__main__":
    sys.exit(main())
