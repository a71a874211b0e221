"""Multi-camera RGB-D recordings in the BEHAVE layout, for evaluating the runtime.

    python -m scenegen.recording --scenario chair_hand --out cache/recordings
    python -m scenegen.recording --scenario lab --seed 1000 --frames 10 --out cache/recordings
    python -m scenegen.recording --list

A recording is one BEHAVE dataset root, OUT/<name>/ (name: <scenario>_s<seed>, or --name):
static calibrated cameras mounted high towards the room corners, all looking at the central
area where the scenario's objects stand, move and are used by people, rendered with Cycles
(scenegen/blender.py) at every stamp t0001.000, t0002.000, ... Written with edgemap/behave.py:
the plain BEHAVE files that BEHAVE's own loader reads (colour, depth in mm with sensor noise,
the primary object's mask, pose pickle and posed template, person masks, calibration with ray
tables) plus the project's extensions (objects.json, objects_gt.json with every object's pose
and 2D keypoints, instance masks, floor.json); see docs/recordings.md and docs/edge.md.
`--upgrade ROOT` adds what an older generator did not write, without rendering.

World frame: the scene's own (z up, floor z = 0, the room spans [0, W] x [0, D]).

Resumable: a frame-set (every camera at one stamp) is written into sequences/<seq>/.partial/
and renamed into place when complete, so a frame folder exists only when whole; a restart
skips those. Deterministic: the scene comes from the seed, the depth noise of camera k at
frame f from the generator seeded with (seed, f, k), and Cycles uses a fixed seed.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import trimesh
from tqdm import tqdm

from edgemap import behave, geometry, masks
from edgemap.config import REPO_ROOT, add_config_args, load_config, save_config
from edgemap.fileio import atomic_write_bytes, atomic_write_text
from edgemap.objects import ObjectModel, load_object
from scenegen import scene as S
from scenegen.depthnoise import DepthNoise
from scenegen.labels import depth_tolerance, labelled_pose, visibility
from scenegen.materials import blackbody_rgb
from scenegen.scenarios import HELD_OUT_SEEDS, SCENARIOS, Scenario, check_scenario, get_scenario

GENERATOR = "scenegen.recording 1.1"
PARTIAL = ".partial"


# ---------------------------------------------------------------- objects

def behave_name(name: str) -> str:
    """BEHAVE object names carry no underscores (sequence names are split on them)."""
    return "".join(ch for ch in name if ch.isalnum())


def catalogue_entries(cfg: dict) -> list[dict]:
    """Entries of the object catalogue in the configured split, with absolute folders."""
    path = Path(cfg["objects"]["catalogue"])
    path = path if path.is_absolute() else REPO_ROOT / path
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"{path}: cannot read the object catalogue ({e})") from None
    entries = doc.get("objects") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise SystemExit(f"{path}: field 'objects' must be a list of object entries")
    split = cfg["objects"]["split"]
    out = []
    for i, e in enumerate(entries):
        if not isinstance(e, dict) or not all(isinstance(e.get(k), str) for k in ("folder", "class", "split")):
            raise SystemExit(f"{path}: objects[{i}] needs string fields 'folder', 'class' and 'split'")
        if e["split"] == split:
            out.append({**e, "folder": str((path.parent / e["folder"]).resolve())})
    return out


def pick_objects(rng: np.random.Generator, cfg: dict, scenario: Scenario) -> list[ObjectModel]:
    """One catalogue instance per scenario object; different instances while there are any."""
    entries = catalogue_entries(cfg)
    used: list[str] = []
    models = []
    for i, spec in enumerate(scenario.objects):
        cands = [e["folder"] for e in entries if e["class"] == spec.cls and spec.style in (None, e.get("style"))]
        if not cands:
            raise SystemExit(f"scenario {scenario.name}: objects[{i}]: no {spec.cls} (style {spec.style}) in split "
                             f"{cfg['objects']['split']!r} of {cfg['objects']['catalogue']}")
        fresh = [c for c in cands if c not in used] or cands
        folder = fresh[int(rng.integers(len(fresh)))]
        used.append(folder)
        models.append(load_object(folder))
    return models


# ---------------------------------------------------------------- scene

class NoRoom(RuntimeError):
    """A scene draw found no free floor for an object; the caller draws again."""


class CentralFloor(S.Floor):
    """scenegen.scene.Floor whose random points fall in a square around the room centre once
    `central` is set: the objects and people of a scenario stay where every camera looks."""

    def __init__(self, room: dict, frames: int, half: float):
        super().__init__(room, frames)
        self.half, self.central = half, False

    def random_point(self, rng, r):
        if not self.central:
            return super().random_point(rng, r)
        c = np.array([self.room["width"], self.room["depth"]]) / 2
        h = np.minimum(self.half, c - r - 0.05)
        return c + rng.uniform(-1, 1, 2) * np.maximum(h, 0.0)


def _place_target(rng, floor, scene_cfg, spec, model, j: int, F: int) -> tuple[S.Item, dict]:
    """One target moving as spec says: (item, its motion record {tipped, moved, radius, path})."""
    cfg = dict(scene_cfg, targets=[1, 1], move_distance=list(spec.move_m), max_turn_deg=spec.max_turn_deg,
               tip_prob=0.0)
    for _ in range(5):
        got, meta = S.sample_targets(rng, floor, cfg, [model], F)
        if got:
            it = got[0]
            record = meta[it.name]
            # sample_targets numbers from 0 on every call: give this object its own id and
            # floor owner name (a pusher's placement ignores its own target by that name).
            it.name, it.instance_id = f"target{j}_{model.name}", S.TARGET_ID0 + j
            _, c, r = floor.taken[-1]
            floor.taken[-1] = (f"target{j}", c, r)
            return it, record
    raise NoRoom(f"could not place {model.name} in the central area")


def face_motion(rng, item: S.Item, path: np.ndarray, model: ObjectModel, spread_deg: float = 12.0) -> None:
    """Turn a pushed chair about its footprint centre so that its front leads along its path:
    a person pushing a chair stands behind the backrest. The footprint circle (what the
    collision checks use) does not change under this turn.

    path: (F, 2) footprint centres, the item's motion record."""
    F = len(item.poses)
    offset = np.radians(rng.uniform(-1, 1) * spread_deg)
    fwd = model.forward_mesh()
    poses = []
    for f in range(F):
        d = path[min(f + 1, F - 1)] - path[max(f - 1, 0)]
        T = item.pose(f)
        now = T[:3, :3] @ fwd
        turn = np.arctan2(d[1], d[0]) + offset - np.arctan2(now[1], now[0])
        poses.append(S._lst(geometry.rotation_about_axis([0, 0, 1.0], turn, [*path[f], 0.0]) @ T))
    item.poses = poses


POSE_PROBS = {"stand": [1, 0, 0, 0], "walk": [0, 1, 0, 0], "sit": [0, 0, 1, 0], "push": [0, 0, 0, 1]}


def _place_person(rng, floor, scene_cfg, spec, targets, meta, pool, F, j: int) -> list[S.Item]:
    """Items of one person doing spec.action, through scenegen.scene.sample_people with that
    pose only and only its target on offer (it falls back to walking or standing where a
    pusher or sitter finds no room, and returns nothing where a walker finds none)."""
    cfg = dict(scene_cfg, people=[1, 1], pose_probs=POSE_PROBS[spec.action])
    offer = [targets[spec.target]] if spec.target is not None else []
    items = S.sample_people(rng, floor, cfg, offer, meta, pool, F)
    for it in items:  # sample_people numbers from 0 on every call
        it.name = f"person{j}_" + it.name.split("_", 1)[1]
        it.instance_id = S.PERSON_ID0 + j
    if items and spec.dressed_like_target:
        dress_like(items, targets[spec.target])
    if items:
        _, c, r = floor.taken[-1]
        floor.taken[-1] = (f"person{j}", c, r)
    return items


def dress_like(person: list[S.Item], target: S.Item) -> None:
    """The person's clothes (every part not of skin) in the target's colours, their fabric kept:
    person and chair of one colour, so colour does not tell the occluder from the object.
    Changed after drawing, so the scene's other draws are those of the undressed scenario."""
    for it in person:
        if it.name.rsplit("_", 1)[-1].startswith(("head", "forearm")):
            continue  # skin: head and forearms (hands)
        it.material = {**it.material, "color": list(target.material["color"]),
                       "color2": list(target.material["color2"])}


def sample_recording_scene(rng: np.random.Generator, cfg: dict, scenario: Scenario,
                           models: list[ObjectModel], seed: int, attempts: int = 30) -> S.Scene:
    """The scenario's scene: room, clutter at the walls, its objects and people in the centre,
    lights and the corner cameras. Built from scenegen.scene's samplers; a draw where some
    person cannot do the scenario's action (no room to push, say) is drawn again."""
    scene, actions = None, []
    for attempt in range(attempts):
        try:
            scene, actions = _draw_scene(rng, cfg, scenario, models, seed)
        except NoRoom:
            continue
        if actions == [p.action for p in scenario.people]:
            return scene
    if scene is None:
        raise SystemExit(f"scenario {scenario.name} seed {seed}: no room for its objects in {attempts} draws; "
                         "raise scene.room or lower the scenario's objects")
    print(f"scenario {scenario.name} seed {seed}: people do {actions} after {attempts} draws, "
          f"not {[p.action for p in scenario.people]}", file=sys.stderr)
    return scene


def _draw_scene(rng, cfg, scenario, models, seed) -> tuple[S.Scene, list[str]]:
    F = int(cfg["frames"])
    sc = dict(cfg["scene"])
    if scenario.room_m is not None:
        sc["room"] = {**sc["room"], "width": list(scenario.room_m), "depth": list(scenario.room_m)}
    room = S.sample_room(rng, sc)
    floor = CentralFloor(room, F, scenario.area_half_m)
    items = S.room_items(rng, room, sc)
    items += S.sample_distractors(rng, floor, sc)
    floor.central = True
    targets, meta = [], {}
    for j, (spec, m) in enumerate(zip(scenario.objects, models)):
        it, record = _place_target(rng, floor, sc, spec, m, j, F)
        targets.append(it)
        meta[it.name] = record
    for p in scenario.people:
        if p.action == "push" and models[p.target].cls == "chair":
            face_motion(rng, targets[p.target], meta[targets[p.target].name]["path"], models[p.target])
    items += targets
    pool = {str(m.folder): m for m in models}
    actions = []
    for j, spec in enumerate(scenario.people):
        person = _place_person(rng, floor, sc, spec, targets, meta, pool, F, j)
        actions.append(person[0].name.split("_")[1] if person else "none")
        items += person
    world = {"color": blackbody_rgb(float(rng.uniform(5000, 8000))), "strength": float(rng.uniform(0.02, 0.2))}
    cams = place_cameras(rng, room, cfg, targets)
    return S.Scene(int(seed), models[0].cls, F, room, items, S.sample_lights(rng, room, sc), cams, world), actions


def place_cameras(rng: np.random.Generator, room: dict, cfg: dict, targets: list[S.Item]) -> list[S.CameraSpec]:
    """Static sensors high on the walls towards the room corners, pitched down at the centre of
    the objects' paths. Two cameras take opposite corners; other counts spread evenly."""
    cc = cfg["cameras"]
    n, w, h = int(cc["count"]), int(cfg["width"]), int(cfg["height"])
    pts = np.concatenate([np.asarray([np.asarray(p)[:3, 3] for p in t.poses]) for t in targets])
    centre = np.array([*pts[:, :2].mean(0), float(cc["aim_height_m"])])
    W, D = room["width"], room["depth"]
    corners = np.array([[0, 0], [W, 0], [W, D], [0, D]], float)
    corner_yaw = np.arctan2(corners[:, 1] - centre[1], corners[:, 0] - centre[0])
    if n == 4:
        yaws = corner_yaw
    elif n == 2:
        yaws = corner_yaw[[0, 2]]
    else:
        yaws = corner_yaw[0] + 2 * np.pi * np.arange(n) / n
    floor = S.Floor(room, 1)
    hfov = S.SENSORS[cc["sensor"]]
    hfov = float(np.mean(hfov)) if isinstance(hfov, tuple) else float(hfov)
    K = S.intrinsics(hfov, w, h)
    lo, hi = np.radians(cc["pitch_deg"])
    cams = []
    for k, yaw0 in enumerate(yaws):
        yaw = yaw0 + np.radians(rng.uniform(-1, 1) * cc["yaw_jitter_deg"])
        d = S._ray_room_dist(floor, centre[:2], yaw) - float(cc["wall_inset_m"])
        z = min(float(rng.uniform(*cc["height"])), room["height"] - 0.1)
        pos = np.array([*(centre[:2] + d * np.array([np.cos(yaw), np.sin(yaw)])), z])
        aim = centre + np.array([*rng.uniform(-1, 1, 2) * cc["aim_jitter_m"], 0.0])
        dist = np.linalg.norm(aim[:2] - pos[:2])
        pitch = np.clip(np.arctan2(z - aim[2], dist), lo, hi)
        aim[2] = z - np.tan(pitch) * dist
        cams.append(S.CameraSpec(f"k{k}", cc["sensor"], K.tolist(), w, h, S._lst(S.look_at(pos, aim))))
    return cams


# ---------------------------------------------------------------- labels per image

def silhouette(mesh: trimesh.Trimesh, T_cam_mesh: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """(H, W) bool filled silhouette of a mesh, ignoring every occluder (BEHAVE renders the
    fitted object alone). Triangles rasterised with OpenCV; faces behind the camera are left
    out (the objects here stand well in front of every camera)."""
    v = geometry.transform_points(T_cam_mesh, np.asarray(mesh.vertices, float))
    faces = np.asarray(mesh.faces)
    front = (v[faces, 2] > 0.05).all(1)
    uv = v[:, :2] / np.maximum(v[:, 2:3], 1e-6) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    # fillPoly takes integer vertices; 4 fractional bits keep sub-pixel accuracy.
    tri = np.round(uv[faces[front]] * 16).astype(np.int32)
    out = np.zeros((h, w), np.uint8)
    cv2.fillPoly(out, list(tri), 1, lineType=cv2.LINE_8, shift=4)
    return out > 0


def image_labels(scene: S.Scene, frame: int, cam_index: int, layers: dict, models: dict, cfg: dict) -> dict:
    """Masks and per-object keypoints of one rendered image.

    Returns instance (H, W) uint16 ids of the targets and the static scene (edgemap.masks),
    person (H, W) bool, primary (H, W) bool (the
    first object's silhouette where it is visible or hidden only by a person) and
    keypoints {instance_id: (K, 3) [u, v, visibility]}."""
    inst, depth = layers["instance"], layers["depth"]
    K, T_world_cam = layers["K"], layers["T_world_cam"]
    T_cam_world = geometry.invert_T(T_world_cam)
    targets = scene.targets()
    is_target, person = masks.is_target(inst), masks.is_person(inst)
    first = targets[0]
    m0 = models[first.shape["folder"]]
    sil = silhouette(m0.mesh, T_cam_world @ first.pose(frame), K, depth.shape[1], depth.shape[0])
    primary = (inst == first.instance_id) | (sil & person)
    kps = {}
    for it in targets:
        model = models[it.shape["folder"]]
        _, kp_world, _ = labelled_pose(model, it.pose(frame), T_world_cam[:3, 3])
        uv, z = geometry.project(K, T_cam_world, kp_world)
        tol = depth_tolerance(z, K[0, 0], cfg["labels"])
        v = visibility(uv, z, depth, inst, it.instance_id, tol, int(cfg["labels"]["mask_radius_px"]))
        kp = np.zeros((len(v), 3))
        kp[v > 0, :2] = uv[v > 0]
        kp[:, 2] = v
        kps[it.instance_id] = kp
    # Targets and the static scene keep their ids; persons have their own mask.
    keep = is_target | masks.is_static(inst)
    return {"instance": np.where(keep, inst, 0).astype(np.uint16), "person": person, "primary": primary,
            "keypoints": kps}


# ---------------------------------------------------------------- static files

def sequence_name(cfg: dict, scenario: Scenario, primary: ObjectModel) -> str:
    return f"{cfg['date']}_{cfg['subject']}_{behave_name(primary.name)}_{scenario.action}"


def copy_object(model: ObjectModel, root: Path) -> Path:
    """The object folder (object.json + mesh) as root/object/<behave name>/, renamed to its
    BEHAVE name, and BEHAVE's templates objects/<name>/<name>.obj and <name>_f<faces>.ply."""
    name = behave_name(model.name)
    dst = root / "object" / name
    data = json.loads(model.json_path.read_text())
    mesh_rel = data["mesh"]
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(model.folder / mesh_rel, dst / Path(mesh_rel).name)
    data.update(name=name, mesh=Path(mesh_rel).name,
                source=f"{data.get('source', '')}; copied by {GENERATOR} from catalogue object {model.name}".lstrip("; "))
    atomic_write_text(dst / "object.json", json.dumps(data, indent=1) + "\n")
    plain = trimesh.Trimesh(np.asarray(model.mesh.vertices), np.asarray(model.mesh.faces), process=False)
    tdir = root / "objects" / name
    atomic_write_bytes(tdir / f"{name}.obj", plain.export(file_type="obj").encode())
    atomic_write_bytes(tdir / f"{name}_f{len(plain.faces)}.ply", plain.export(file_type="ply"))
    return dst


def write_static(root: Path, seq_dir: Path, cfg: dict, scene: S.Scene, scenario: Scenario,
                 models: list[ObjectModel]) -> dict:
    """Calibration, floor, object folders and templates, info.json, objects.json, scene.json.
    Returns {object folder: its BEHAVE template (trimesh)} for the pose fits."""
    # BEHAVE's per-pixel ray table (2.4 MB a camera at 640x480): its loader's KinectTransform
    # needs it; this project's reader falls back to K, the same for these undistorted cameras.
    cams = [behave.Camera(k, c.K_np, c.T_np, c.width, c.height, np.zeros(0),
                          behave.pointcloud_table_from_K(c.K_np, c.width, c.height) if cfg["pointcloud_table"] else None)
            for k, c in enumerate(scene.cameras)]
    behave.save_calibration(root, cfg["date"], cams)
    behave.save_floor(root, cfg["date"], np.array([0.0, 0.0, 1.0, 0.0]))  # z up, floor z = 0
    entries, templates, done = [], {}, set()
    for m in models:
        if str(m.folder) in done:
            continue
        done.add(str(m.folder))
        dst = copy_object(m, root)
        # The fits pose the centred template exactly as edgemap.behave reads them back.
        templates[str(m.folder)] = behave.load_template(root, behave_name(m.name))
        entries.append({"name": behave_name(m.name), "class": m.cls,
                        "folder": os.path.relpath(dst, seq_dir), "catalogue_name": m.name})
    seq_dir.mkdir(parents=True, exist_ok=True)
    behave.save_objects(seq_dir, entries)
    behave.save_info(seq_dir, cfg["date"], behave_name(models[0].name), list(range(len(cams))),
                     generator=GENERATOR, scenario=scenario.name, seed=int(scene.seed), world="z up, floor z = 0")
    atomic_write_text(root / "scene.json", json.dumps(scene.to_dict()))
    return templates


# ---------------------------------------------------------------- frame-sets

def frame_done(seq_dir: Path, stamp: float) -> bool:
    return (seq_dir / behave.frame_name(stamp) / "objects_gt.json").is_file()


def write_frame_set(renderer, scene: S.Scene, frame: int, stamp: float, seq_dir: Path, cfg: dict,
                    models: dict, templates: dict, noise: DepthNoise | None) -> list[float]:
    """Render every camera at one frame and write the frame folder atomically (built under
    .partial/, then renamed). Returns the render seconds per camera."""
    name = behave.frame_name(stamp)
    tmp_seq = seq_dir / PARTIAL
    shutil.rmtree(tmp_seq / name, ignore_errors=True)  # the rest of a run that was cut off
    targets = scene.targets()
    gt = {it.instance_id: {"name": behave_name(models[it.shape["folder"]].name),
                           "class": models[it.shape["folder"]].cls, "instance_id": it.instance_id,
                           "T_world_object": it.pose(frame), "keypoints_2d": {}} for it in targets}
    seconds = []
    for k in range(len(scene.cameras)):
        t = time.perf_counter()
        layers = renderer.render(scene, frame, k)
        seconds.append(time.perf_counter() - t)
        lab = image_labels(scene, frame, k, layers, models, cfg)
        depth = layers["depth"]
        if noise is not None:
            rng = np.random.default_rng([int(scene.seed), frame, k])
            depth = noise.apply(depth, float(layers["K"][0, 0]), rng, layers["rgb"])
        behave.save_frame(tmp_seq, stamp, k, layers["rgb"], depth, lab["primary"], lab["person"],
                          lab["instance"], int(cfg["jpeg_quality"]))
        for iid, kp in lab["keypoints"].items():
            gt[iid]["keypoints_2d"][k] = kp
    behave.save_objects_gt(tmp_seq, stamp, list(gt.values()), static_labels=True)
    first = targets[0]
    pname = behave_name(models[first.shape["folder"]].name)
    template = templates[first.shape["folder"]]
    angle, trans = behave.T_world_mesh_to_fit(first.pose(frame), np.asarray(template.vertices, float).mean(0))
    behave.save_fit(tmp_seq / name, pname, angle, trans, template)
    final = seq_dir / name
    if final.exists():  # an incomplete folder from an older writer: replace it whole
        shutil.rmtree(final)
    os.replace(tmp_seq / name, final)
    return seconds


def _check_same_config(root: Path, cfg: dict) -> None:
    """Resuming with another config would mix two scenes in one sequence: refuse, naming the keys."""
    import yaml

    path = root / "config.yaml"
    if not path.is_file():
        return
    old = yaml.safe_load(path.read_text()) or {}

    def flat(d, pre=""):
        return {k2: v2 for k, v in d.items()
                for k2, v2 in (flat(v, f"{pre}{k}.").items() if isinstance(v, dict) else [(f"{pre}{k}", v)])}

    a, b = flat(old), flat(yaml.safe_load(yaml.safe_dump(cfg)))
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        raise SystemExit(f"{path}: this recording was made with other values of {', '.join(diff)}; "
                         "resume with the same config, or pass another --name / --out")


def record(cfg: dict, out: Path, name: str | None = None) -> Path:
    """Render (or finish) one recording; returns its root folder."""
    scenario = get_scenario(cfg["scenario"])
    check_scenario(scenario)
    seed = int(cfg["seed"] if cfg.get("seed") is not None else scenario.seed)
    root = Path(out) / (name or f"{scenario.name}_s{seed:04d}")
    rng = np.random.default_rng(seed)
    models = pick_objects(rng, cfg, scenario)
    scene = sample_recording_scene(rng, cfg, scenario, models, seed)
    by_folder = {str(m.folder): m for m in models}
    seq_dir = root / "sequences" / sequence_name(cfg, scenario, models[0])
    _check_same_config(root, {**cfg, "seed": seed})
    save_config({**cfg, "seed": seed}, root, "config.yaml")
    templates = write_static(root, seq_dir, cfg, scene, scenario, models)
    stamps = [(f + 1) * float(cfg["period_s"]) for f in range(scene.num_frames)]
    pending = [f for f, s in enumerate(stamps) if not frame_done(seq_dir, s)]
    C = len(scene.cameras)
    held = " (held-out seed)" if seed in HELD_OUT_SEEDS else ""
    print(f"{root}: scenario {scenario.name}, seed {seed}{held}, {len(stamps)} frame-sets x {C} cameras "
          f"at {cfg['width']}x{cfg['height']}, {len(stamps) - len(pending)} already done")
    if pending:
        from scenegen.blender import BlenderRenderer, RenderSettings

        renderer = BlenderRenderer(RenderSettings.from_cfg(cfg["render"]))
        noise = DepthNoise() if cfg["depth_noise"]["enabled"] else None
        bar = tqdm(total=len(stamps) * C, initial=(len(stamps) - len(pending)) * C, unit="image", desc=scenario.name)
        times = []
        for f in pending:
            times += write_frame_set(renderer, scene, f, stamps[f], seq_dir, cfg, by_folder, templates, noise)
            bar.update(C)
        bar.close()
        print(f"rendered {len(times)} images: {np.mean(times):.2f} s per image "
              f"(min {np.min(times):.2f}, max {np.max(times):.2f})")
    shutil.rmtree(seq_dir / PARTIAL, ignore_errors=True)
    return root


# ---------------------------------------------------------------- upgrade

def upgrade(path: Path) -> list[Path]:
    """Bring recordings of an older generator up to the current layout without rendering:
    the ray tables, the JPEG copies of the masks, the fit meshes beside the pose pickles and
    the fits' category folder (what BEHAVE's own loader and tools read). Files that are
    already there are kept. `path`: anything edgemap.behave.find_sequences takes. Returns the
    files written."""
    written = []
    for seq_dir in behave.find_sequences(path):
        seq = behave.load_sequence(seq_dir)
        written += _upgrade_tables(seq)
        quality, cfg_written = _upgrade_config(seq.root)
        written += cfg_written
        template = behave.load_template(seq.root, seq.object_name)
        for fp in seq.frames:
            written += _upgrade_frame(seq, fp, template, quality)
        info = dict(seq.info, generator=GENERATOR)
        if seq.info.get("generator", GENERATOR) != GENERATOR:
            written.append(atomic_write_text(seq_dir / "info.json", json.dumps(info, indent=1) + "\n"))
    return written


def _upgrade_tables(seq: behave.Sequence) -> list[Path]:
    intr = (seq.folder / seq.info["intrinsic"]).resolve()
    out = []
    for k, cam in seq.cameras.items():
        if cam.pointcloud_table is not None:
            continue
        if np.any(cam.dist):  # a pinhole table would not be the camera's rays
            raise SystemExit(f"{intr / str(k) / 'calibration.json'}: field 'color.opencv': has distortion; "
                             "cannot write its ray table from K")
        table = behave.pointcloud_table_from_K(cam.K, cam.width, cam.height)
        out.append(behave.save_pointcloud_table(intr / str(k) / "pointcloud_table.npy", table))
    return out


def _upgrade_config(root: Path) -> tuple[int, list[Path]]:
    """config.yaml says the tables are there now: (its JPEG quality for the masks, files written)."""
    import yaml

    path = root / "config.yaml"
    cfg = (yaml.safe_load(path.read_text()) or {}) if path.is_file() else {}
    written = []
    if cfg and not cfg.get("pointcloud_table", True):
        cfg["pointcloud_table"] = True
        written.append(save_config(cfg, root, "config.yaml"))
    return int(cfg.get("jpeg_quality", 90)), written


def _upgrade_frame(seq: behave.Sequence, fp: behave.FramePaths, template, quality: int) -> list[Path]:
    out = []
    for k in seq.cameras:
        for src in (fp.object_mask[k], fp.person_mask[k]):
            if src is not None and src.suffix == ".png" and not src.with_suffix(".jpg").is_file():
                out += behave.save_mask(src.with_suffix(""), behave.load_mask(src), quality, (".jpg",))
    if fp.fit is None:
        return out
    name, cat = seq.object_name, behave.fit_category(seq.object_name)
    wanted = [fp.folder / n / "fit01" / f"{n}_fit.{ext}" for n in {name, cat} for ext in ("pkl", "ply")]
    if all(p.is_file() for p in wanted):
        return out
    if template is None:
        raise SystemExit(f"{seq.root / 'objects' / name}: no simplified template {name}_f*.ply to pose the fit mesh")
    return out + behave.save_fit(fp.folder, name, *behave.load_fit_pkl(fp.fit), template)


# ---------------------------------------------------------------- CLI

def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m scenegen.recording", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="folder that receives the recording root <scenario>_s<seed>/ (or --name)")
    p.add_argument("--name", help="name of the recording root inside --out")
    p.add_argument("--scenario", help=f"one of {', '.join(SCENARIOS)} (config key scenario)")
    p.add_argument("--seed", type=int, help="scene seed (config key seed); held-out seeds are 1000 and up")
    p.add_argument("--frames", type=int, help="frame-sets (config key frames)")
    p.add_argument("--cameras", type=int, help="number of cameras (config key cameras.count)")
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--no-depth-noise", action="store_true", help="write the rendered depth without sensor noise")
    p.add_argument("--count", type=int, default=None,
                   help="render this many recordings, seeds --seed, --seed + 1, ..., cycling through --scenario "
                        "(a comma-separated list; default: every scenario): training data for the segmentation "
                        "(docs/recordings.md); finished ones are skipped")
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument("--upgrade", nargs="+", metavar="ROOT",
                   help="bring existing recordings up to the current layout without rendering (ray tables, "
                        "JPEG masks, fit meshes, category fit folders) and exit")
    add_config_args(p, "recording.yaml")
    return p


def main(argv=None) -> int:
    args = get_args_parser().parse_args(argv)
    if args.list:
        for s in SCENARIOS.values():
            print(f"{s.name:12s} seed {s.seed:3d}  {s.description}")
        print(f"held-out seeds (never used for tuning): {HELD_OUT_SEEDS.start}-{HELD_OUT_SEEDS.stop - 1}")
        return 0
    if args.upgrade:
        for root in args.upgrade:
            print(f"{root}: {len(upgrade(Path(root)))} files written")
        return 0
    if not args.out:
        raise SystemExit("--out is required")
    cfg = load_config(args.config, args.overrides)
    if args.count is not None:
        return record_many(cfg, Path(args.out), args)
    record(with_shortcuts(cfg, args, scenario=args.scenario, seed=args.seed), Path(args.out), args.name)
    return 0


def with_shortcuts(cfg: dict, args, **keys) -> dict:
    """A copy of cfg with the CLI's shortcut flags (and `keys`, where not None) applied."""
    cfg = json.loads(json.dumps(cfg))
    for key, value in (*keys.items(), ("frames", args.frames), ("width", args.width), ("height", args.height)):
        if value is not None:
            cfg[key] = value
    if args.cameras is not None:
        cfg["cameras"]["count"] = args.cameras
    if args.no_depth_noise:
        cfg["depth_noise"]["enabled"] = False
    return cfg


def record_many(cfg: dict, out: Path, args) -> int:
    """--count N recordings with consecutive seeds, the scenarios in turn (one process: the
    Blender scene is rebuilt for each). Held-out seeds are refused for objects other than the
    test split's: training on an evaluation seed's room would leak it into the report."""
    names = args.scenario.split(",") if args.scenario else list(SCENARIOS)
    for n in names:
        get_scenario(n)
    if args.seed is None:
        raise SystemExit("--count needs --seed (the first seed)")
    seeds = range(args.seed, args.seed + args.count)
    split = cfg["objects"].get("split")
    if split != "test" and any(s in HELD_OUT_SEEDS for s in seeds):
        raise SystemExit(f"--seed {args.seed} --count {args.count}: seeds {HELD_OUT_SEEDS.start}-"
                         f"{HELD_OUT_SEEDS.stop - 1} are held out for evaluation; use others for objects.split {split}")
    t0 = time.perf_counter()
    for i, seed in enumerate(seeds):
        one = with_shortcuts(cfg, args, scenario=names[i % len(names)], seed=seed)
        eta = "" if i == 0 else f", about {(time.perf_counter() - t0) / i * (args.count - i) / 60:.0f} min left"
        print(f"recording {i + 1} of {args.count}{eta}", flush=True)
        record(one, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
