"""Scene sampling as plain data (no bpy): rooms, materials, lights, distractors, people,
moving target objects and cameras, all drawn from one passed numpy Generator.

A Scene is JSON-serialisable (`to_dict` / `Scene.from_dict`). scenegen/blender.py turns it into
pixels; scenegen/labels.py turns it plus the rendered layers into keypoint labels.

World frame: z up, floor at z = 0, the room's rectangle spans [0, width] x [0, depth]. An
L-shaped room is the rectangle minus a full-height block in one corner.

Target objects move over the floor along smooth quadratic Bezier paths. Collisions are
checked with 2D footprint circles at every frame in numpy instead of Blender physics: the
objects slide upright (or lie still when tipped), so a rigid-body simulation would only add
render-time cost and non-determinism across Blender builds for the same outcome.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from edgemap import masks
from edgemap.geometry import make_T, transform_points
from edgemap.objects import ObjectModel
from scenegen import people as P
from scenegen.materials import (CEILING_KINDS, FLOOR_KINDS, OBJECT_KINDS, WALL_KINDS, blackbody_rgb,
                                sample_material, sample_of)

# Instance ids written into the instance pass and the masks (edgemap.masks): targets 1..999
# (target index + 1), people 1000 + j, the room's floor, walls and ceiling one id each (windows
# are wall), distractors (the static scene's furniture and clutter) 3100 + j; 0 is empty space.
TARGET_ID0, PERSON_ID0 = masks.TARGETS[0], masks.PERSONS[0]

# Camera models: horizontal field of view in degrees. Pixels are square; the vertical field
# of view follows from the image aspect (the real sensors' 65 and 59 degrees come from their
# own aspect ratios).
SENSORS = {"realsense_d455_color": 90.0, "kinect_azure_color": 90.0, "narrow": (60.0, 75.0)}


@dataclass
class Item:
    """One rigid body. `poses` holds one (4,4) T_world_item (static) or one per frame."""

    name: str
    role: str  # structure | window | distractor | person | target
    shape: dict  # box{size} | capsule{radius,height} | sphere{radius} | cylinder{radius,height} | object{folder}
    material: dict
    instance_id: int
    poses: list

    def pose(self, frame: int) -> np.ndarray:
        return np.asarray(self.poses[frame if len(self.poses) > 1 else 0], float)


@dataclass
class CameraSpec:
    """A camera of a scene description (JSON-ready lists): what the renderer places. The
    recordings' writer turns each into the project's one camera type, edgemap.calibration.Camera."""

    name: str
    sensor: str
    K: list  # (3,3) OpenCV pinhole
    width: int
    height: int
    T_world_cam: list  # (4,4) OpenCV axes: x right, y down, z forward

    @property
    def K_np(self) -> np.ndarray:
        return np.asarray(self.K, float)

    @property
    def T_np(self) -> np.ndarray:
        return np.asarray(self.T_world_cam, float)


@dataclass
class Scene:
    seed: int
    cls: str
    num_frames: int
    room: dict
    items: list = field(default_factory=list)
    lights: list = field(default_factory=list)
    cameras: list = field(default_factory=list)
    world: dict = field(default_factory=dict)

    def targets(self) -> list[Item]:
        return [it for it in self.items if it.role == "target"]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Scene":
        d = dict(d)
        d["items"] = [Item(**it) for it in d.get("items", [])]
        d["cameras"] = [CameraSpec(**c) for c in d.get("cameras", [])]
        return cls(**d)


def _lst(T: np.ndarray) -> list:
    return np.round(np.asarray(T, float), 9).tolist()


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


class Floor:
    """Free floor space of the room and the footprint circles already taken, per frame."""

    def __init__(self, room: dict, frames: int):
        self.room, self.frames = room, frames
        self.taken: list[tuple[str, np.ndarray, float]] = []  # (owner, (F,2) centres, radius)

    def inside(self, xy: np.ndarray, r: float) -> bool:
        """xy (N,2) all at least r inside the walls and outside the corner block."""
        W, D = self.room["width"], self.room["depth"]
        xy = np.atleast_2d(xy)
        ok = (xy[:, 0] >= r) & (xy[:, 0] <= W - r) & (xy[:, 1] >= r) & (xy[:, 1] <= D - r)
        b = self.room.get("block")
        if b:
            in_block = (xy[:, 0] >= b[0] - r) & (xy[:, 0] <= b[2] + r) & (xy[:, 1] >= b[1] - r) & (xy[:, 1] <= b[3] + r)
            ok &= ~in_block
        return bool(ok.all())

    def free(self, centres: np.ndarray, r: float, ignore: tuple = ()) -> bool:
        centres = np.broadcast_to(np.atleast_2d(centres), (self.frames, 2))
        if not self.inside(centres, r):
            return False
        for owner, c, rr in self.taken:
            if owner in ignore:
                continue
            if np.any(np.linalg.norm(centres - c, axis=1) < r + rr):
                return False
        return True

    def take(self, owner: str, centres: np.ndarray, r: float) -> None:
        self.taken.append((owner, np.broadcast_to(np.atleast_2d(centres), (self.frames, 2)).copy(), r))

    def random_point(self, rng: np.random.Generator, r: float) -> np.ndarray:
        W, D = self.room["width"], self.room["depth"]
        return np.array([rng.uniform(r, max(r, W - r)), rng.uniform(r, max(r, D - r))])


# ---------------------------------------------------------------- room

def sample_room(rng: np.random.Generator, cfg: dict) -> dict:
    rc = cfg["room"]
    W, D, H = (float(rng.uniform(*rc["width"])), float(rng.uniform(*rc["depth"])), float(rng.uniform(*rc["height"])))
    room = {"width": W, "depth": D, "height": H, "block": None,
            "floor": sample_of(rng, FLOOR_KINDS), "wall": sample_of(rng, WALL_KINDS),
            "ceiling": sample_of(rng, CEILING_KINDS)}
    if rng.random() < rc.get("l_shape_prob", 0.0):
        bw, bd = W * rng.uniform(0.25, 0.45), D * rng.uniform(0.25, 0.45)
        corner = int(rng.integers(4))
        x0 = 0.0 if corner in (0, 3) else W - bw
        y0 = 0.0 if corner in (0, 1) else D - bd
        room["block"] = [x0, y0, x0 + bw, y0 + bd]
    return room


def _box(name, role, size, centre, material, iid=0, yaw=0.0) -> Item:
    return Item(name, role, {"kind": "box", "size": [float(s) for s in size]}, material, iid,
                [_lst(make_T(_rz(yaw), centre))])


def room_items(rng: np.random.Generator, room: dict, cfg: dict) -> list[Item]:
    """Floor, ceiling, four walls, the L-shape block and emissive windows."""
    W, D, H, t = room["width"], room["depth"], room["height"], 0.1
    wall = masks.WALL
    items = [
        _box("floor", "structure", (W + 2 * t, D + 2 * t, t), (W / 2, D / 2, -t / 2), room["floor"], masks.FLOOR),
        _box("ceiling", "structure", (W + 2 * t, D + 2 * t, t), (W / 2, D / 2, H + t / 2), room["ceiling"],
             masks.CEILING),
        _box("wall_s", "structure", (W + 2 * t, t, H), (W / 2, -t / 2, H / 2), room["wall"], wall),
        _box("wall_n", "structure", (W + 2 * t, t, H), (W / 2, D + t / 2, H / 2), room["wall"], wall),
        _box("wall_w", "structure", (t, D, H), (-t / 2, D / 2, H / 2), room["wall"], wall),
        _box("wall_e", "structure", (t, D, H), (W + t / 2, D / 2, H / 2), room["wall"], wall),
    ]
    b = room.get("block")
    if b:
        items.append(_box("block", "structure", (b[2] - b[0], b[3] - b[1], H),
                          ((b[0] + b[2]) / 2, (b[1] + b[3]) / 2, H / 2), room["wall"], wall))
    if rng.random() < cfg.get("window_prob", 0.5):
        for k in range(int(rng.integers(1, 3))):
            side = int(rng.integers(4))
            length = W if side in (0, 2) else D
            ww, wh = rng.uniform(0.8, 1.8), rng.uniform(0.9, 1.5)
            s = rng.uniform(ww / 2 + 0.2, max(ww / 2 + 0.21, length - ww / 2 - 0.2))
            z = rng.uniform(0.8, max(0.81, H - wh - 0.2)) + wh / 2
            kelvin = rng.uniform(5500, 9000)  # daylight to overcast sky
            mat = {"kind": "emission", "color": blackbody_rgb(kelvin), "strength": float(rng.uniform(2, 8))}
            eps = 0.002
            centre, size = {0: ((s, eps, z), (ww, 0.001, wh)), 1: ((W - eps, s, z), (0.001, ww, wh)),
                            2: ((s, D - eps, z), (ww, 0.001, wh)), 3: ((eps, s, z), (0.001, ww, wh))}[side]
            items.append(_box(f"window{k}", "window", size, centre, mat, wall))  # windows are wall (edgemap.masks)
    return items


# ---------------------------------------------------------------- distractors

def _wall_slot(rng, floor: Floor, depth: float, width: float):
    """A position with its back against a random wall: (centre xy, yaw facing the room)."""
    room = floor.room
    W, D = room["width"], room["depth"]
    wall = int(rng.integers(4))
    if wall == 0:
        return np.array([rng.uniform(width / 2, W - width / 2), depth / 2 + 0.01]), np.pi / 2
    if wall == 1:
        return np.array([W - depth / 2 - 0.01, rng.uniform(width / 2, D - width / 2)]), np.pi
    if wall == 2:
        return np.array([rng.uniform(width / 2, W - width / 2), D - depth / 2 - 0.01]), -np.pi / 2
    return np.array([depth / 2 + 0.01, rng.uniform(width / 2, D - width / 2)]), 0.0


def _compose(name, parts, xy, yaw, iid) -> list[Item]:
    """Parts given as (shape, material, local centre (3,)) -> items posed at xy, yaw."""
    T0 = make_T(_rz(yaw), [xy[0], xy[1], 0.0])
    return [Item(f"{name}_{i}", "distractor", shape, mat, iid, [_lst(T0 @ make_T(np.eye(3), c))])
            for i, (shape, mat, c) in enumerate(parts)]


def _shelf(rng):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.28, 0.4), rng.uniform(1.0, 2.0)
    m = sample_of(rng, ("wood", "metal", "plastic"))
    t = 0.02
    parts = [({"kind": "box", "size": [d, t, h]}, m, (0, w / 2 - t / 2, h / 2)),
             ({"kind": "box", "size": [d, t, h]}, m, (0, -w / 2 + t / 2, h / 2)),
             ({"kind": "box", "size": [t, w, h]}, m, (-d / 2 + t / 2, 0, h / 2))]
    n = int(rng.integers(3, 6))
    for k in range(n):
        z = 0.05 + k * (h - 0.07) / (n - 1)
        parts.append(({"kind": "box", "size": [d, w - 2 * t, t]}, m, (0, 0, z)))
        for _ in range(int(rng.integers(0, 4))):  # clutter on the boards
            s = rng.uniform(0.05, 0.2, 3) * [1, 1, 1.5]
            s = np.minimum(s, [d * 0.9, w * 0.3, max(0.03, (h - 0.07) / (n - 1) - 0.05)])
            parts.append(({"kind": "box", "size": s.tolist()}, sample_of(rng, OBJECT_KINDS),
                          (rng.uniform(-d / 4, d / 4), rng.uniform(-w / 3, w / 3), z + t / 2 + s[2] / 2)))
    return parts, d, w


def _cabinet(rng):
    w, d, h = rng.uniform(0.5, 1.4), rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.1)
    m, m2 = sample_of(rng, ("wood", "plastic", "metal")), sample_of(rng, ("wood", "plastic"))
    parts = [({"kind": "box", "size": [d, w, h]}, m, (0, 0, h / 2)),
             ({"kind": "box", "size": [0.015, w * 0.96, h * 0.9]}, m2, (d / 2 + 0.007, 0, h / 2)),
             ({"kind": "cylinder", "radius": 0.012, "height": 0.12}, sample_material(rng, "metal"),
              (d / 2 + 0.03, w * 0.3, h * 0.6))]
    return parts, d, w


def _floor_box(rng):
    s = rng.uniform(0.2, 0.6, 3)
    parts = [({"kind": "box", "size": s.tolist()}, sample_of(rng, ("plastic", "wood", "fabric")), (0, 0, s[2] / 2))]
    if rng.random() < 0.4:  # a second box stacked on top
        s2 = s * rng.uniform(0.5, 0.9, 3)
        parts.append(({"kind": "box", "size": s2.tolist()}, sample_of(rng, ("plastic", "fabric")),
                      (0, 0, s[2] + s2[2] / 2)))
    return parts, s[0], s[1]


def _plant(rng):
    r, h = rng.uniform(0.1, 0.22), rng.uniform(0.2, 0.45)
    green = sample_material(rng, "fabric")
    from scenegen.materials import hsv_to_rgb

    green["color"] = hsv_to_rgb(rng.uniform(0.22, 0.38), rng.uniform(0.4, 0.9), rng.uniform(0.1, 0.5))
    parts = [({"kind": "cylinder", "radius": r, "height": h}, sample_of(rng, ("plastic", "concrete")), (0, 0, h / 2))]
    for _ in range(int(rng.integers(2, 5))):
        fr = rng.uniform(0.12, 0.3)
        parts.append(({"kind": "sphere", "radius": fr}, green,
                      (rng.uniform(-r, r), rng.uniform(-r, r), h + fr * rng.uniform(0.5, 2.5))))
    return parts, 2 * r + 0.2, 2 * r + 0.2


def _clutter(rng):
    parts = []
    for _ in range(int(rng.integers(1, 4))):
        kind = rng.choice(["box", "cylinder", "sphere"])
        s = rng.uniform(0.04, 0.18)
        off = rng.uniform(-0.15, 0.15, 2)
        shape = ({"kind": "box", "size": [s, s * rng.uniform(0.5, 2), s * rng.uniform(0.3, 1.5)]} if kind == "box" else
                 {"kind": "cylinder", "radius": s / 2, "height": s * 1.5} if kind == "cylinder" else
                 {"kind": "sphere", "radius": s / 2})
        zc = {"box": shape.get("size", [0, 0, s])[2] / 2, "cylinder": s * 0.75, "sphere": s / 2}[str(kind)]
        parts.append((shape, sample_of(rng, OBJECT_KINDS), (off[0], off[1], zc)))
    return parts, 0.5, 0.5


DISTRACTORS = {"shelf": (_shelf, True), "cabinet": (_cabinet, True), "box": (_floor_box, False),
               "plant": (_plant, False), "clutter": (_clutter, False)}


def sample_distractors(rng, floor: Floor, cfg: dict) -> list[Item]:
    items = []
    n = int(rng.integers(cfg["distractors"][0], cfg["distractors"][1] + 1))
    kinds = list(DISTRACTORS)
    for j in range(n):
        kind = kinds[int(rng.integers(len(kinds)))]
        make, at_wall = DISTRACTORS[kind]
        parts, d, w = make(rng)
        r = 0.5 * float(np.hypot(d, w))
        for _ in range(20):
            if at_wall:
                xy, yaw = _wall_slot(rng, floor, d, w)
                ok = floor.free(xy, 0.01) and floor.inside(xy, d / 2 - 0.02) and _no_overlap(floor, xy, r)
            else:
                xy, yaw = floor.random_point(rng, r), float(rng.uniform(-np.pi, np.pi))
                ok = floor.free(xy, r)
            if ok:
                iid = masks.furniture_id(j)
                floor.take(f"distractor{j}", xy, r)
                items += _compose(f"{kind}{j}", parts, xy, yaw, iid)
                break
    return items


def _no_overlap(floor: Floor, xy, r) -> bool:
    return all(np.linalg.norm(c[0] - xy) >= r + rr for _, c, rr in floor.taken)


# ---------------------------------------------------------------- targets

def _footprint(model: ObjectModel, R_canon: np.ndarray) -> tuple[float, float, np.ndarray]:
    """After rotating the canonical object by R_canon: (radius about the origin axis,
    lift so it rests on the floor, xy offset of its footprint centre)."""
    v = model.mesh.vertices @ model.T_canonical_mesh[:3, :3].T + model.T_canonical_mesh[:3, 3]
    v = v @ R_canon.T
    lo, hi = v.min(0), v.max(0)
    c = (lo[:2] + hi[:2]) / 2
    return float(np.linalg.norm(v[:, :2] - c, axis=1).max()), float(-lo[2]), c


def _smooth(t: np.ndarray) -> np.ndarray:
    return t * t * (3 - 2 * t)


def sample_targets(rng, floor: Floor, cfg: dict, pool: list[ObjectModel], F: int) -> tuple[list[Item], dict]:
    """Target items and, per item name, how it moves: {tipped, moved, radius, path (F,2)}."""
    items, meta = [], {}
    n = int(rng.integers(cfg["targets"][0], cfg["targets"][1] + 1))
    t = _smooth(np.linspace(0, 1, F)) if F > 1 else np.zeros(1)
    for j in range(n):
        model = pool[int(rng.integers(len(pool)))]
        material = sample_of(rng, OBJECT_KINDS)
        # Tipped or not is drawn once per item, before the placement tries: drawn anew on every
        # try, the still (tipped) items fit far more often than the moving ones, and large tables
        # came out tipped 3 to 4 times more often than tip_prob.
        tipped = rng.random() < cfg.get("tip_prob", 0.0)
        if tipped:  # lying on a side, the back or the front: still, since nobody pushes it
            axis = [np.array([1.0, 0, 0]), np.array([0, 1.0, 0])][int(rng.integers(2))]
            from scipy.spatial.transform import Rotation

            R_tip = Rotation.from_rotvec(axis * rng.choice([-1, 1]) * np.pi / 2).as_matrix()
        else:
            R_tip = np.eye(3)
        r, lift, c = _footprint(model, R_tip)
        for attempt in range(40):
            p0 = floor.random_point(rng, r)
            # The last tries place a moving item still: skipping the items whose path does not
            # fit would again leave more of the (still) tipped ones.
            dist = 0.0 if tipped or attempt >= 30 else rng.uniform(*cfg["move_distance"])
            ang = rng.uniform(-np.pi, np.pi)
            p2 = p0 + dist * np.array([np.cos(ang), np.sin(ang)])
            p1 = (p0 + p2) / 2 + rng.uniform(-0.3, 0.3) * dist * np.array([-np.sin(ang), np.cos(ang)])
            path = ((1 - t) ** 2)[:, None] * p0 + (2 * (1 - t) * t)[:, None] * p1 + (t ** 2)[:, None] * p2
            yaw0 = rng.uniform(-np.pi, np.pi)
            dyaw = 0.0 if tipped else np.radians(rng.uniform(-1, 1) * cfg.get("max_turn_deg", 60))
            yaws = yaw0 + dyaw * t
            if floor.free(path, r):
                break
        else:
            continue
        poses = []
        for xy, yaw in zip(path, yaws):
            # Footprint centre follows the path; the canonical frame sits under it.
            R = _rz(yaw) @ R_tip
            off = _rz(yaw)[:2, :2] @ c
            T_world_canon = make_T(R, [xy[0] - off[0], xy[1] - off[1], lift])
            poses.append(_lst(T_world_canon @ model.T_canonical_mesh))
        floor.take(f"target{j}", path, r)
        items.append(Item(f"target{j}_{model.name}", "target", {"kind": "object", "folder": str(model.folder)},
                          material, TARGET_ID0 + j, poses))
        meta[items[-1].name] = dict(tipped=bool(tipped), moved=float(dist), radius=r, path=path)
    return items, meta


# ---------------------------------------------------------------- people

def _person_items(name, params, frames_parts, T_frames, iid) -> list[Item]:
    """Per-frame part lists (same parts each frame) and per-frame person poses -> items."""
    out = []
    for k, part in enumerate(frames_parts[0]):
        poses = [_lst(T @ fp[k]["T"]) for fp, T in zip(frames_parts, T_frames)]
        out.append(Item(f"{name}_{part['name']}", "person", part["shape"], part["material"], iid, poses))
    return out


def sample_people(rng, floor: Floor, cfg: dict, targets: list[Item], meta: dict, pool_by_folder: dict,
                  F: int) -> list[Item]:
    items = []
    n = int(rng.integers(cfg["people"][0], cfg["people"][1] + 1))
    used = set()
    for j in range(n):
        params = P.sample_person(rng)
        pose = P.POSES[int(rng.choice(len(P.POSES), p=cfg.get("pose_probs", [0.3, 0.3, 0.15, 0.25])))]
        iid = PERSON_ID0 + j
        placed = None
        free_targets = [t for t in targets if t.name not in used and not meta[t.name]["tipped"]]
        if pose == "push":
            movers = [t for t in free_targets if meta[t.name]["moved"] > 0.2]
            if movers:
                target = movers[int(rng.integers(len(movers)))]
                placed = _pusher(floor, params, target, meta[target.name]["path"], pool_by_folder, F)
        elif pose == "sit":
            chairs = [t for t in free_targets if pool_by_folder[t.shape["folder"]].cls == "chair"
                      and meta[t.name]["moved"] == 0.0]
            if chairs:
                placed = _sitter(params, chairs[int(rng.integers(len(chairs)))], pool_by_folder, F)
        if placed is None:
            pose = "walk" if pose in ("walk", "push") else "stand"
            placed = _walker(rng, floor, params, pose, F)
        if placed is None:
            continue
        target, T_frames, phases, seat = placed
        if target is not None:
            used.add(target.name)
        fparts = [P.parts(params, pose, ph, seat) for ph in phases]
        xy = np.array([T[:2, 3] for T in T_frames])
        floor.take(f"person{j}", xy, P.footprint_radius(params, "stand") * 0.8)
        items += _person_items(f"person{j}_{pose}", params, fparts, T_frames, iid)
    return items


def _walker(rng, floor, params, pose, F):
    r = P.footprint_radius(params, "stand")
    for _ in range(30):
        p0 = floor.random_point(rng, r)
        ang = rng.uniform(-np.pi, np.pi)
        step = rng.uniform(0.25, 0.45) if pose == "walk" else 0.0
        path = p0 + np.arange(F)[:, None] * step * np.array([np.cos(ang), np.sin(ang)])
        if floor.free(path, r):
            T = [make_T(_rz(ang), [x, y, 0]) for x, y in path]
            return None, T, [np.pi / 2 * f + rng.uniform(0, 1) for f in range(F)], 0.45
    return None


def _pusher(floor, params, target: Item, path: np.ndarray, pool_by_folder, F):
    model = pool_by_folder[target.shape["folder"]]
    reach, _ = P.hand_reach(params, "push")
    T_frames = []
    for f in range(F):
        d = path[min(f + 1, F - 1)] - path[max(f - 1, 0)]
        d = d / max(np.linalg.norm(d), 1e-9)
        # Distance from the object's centre to its back surface along -d: support function.
        v = transform_points(target.pose(f), model.mesh.vertices)[:, :2]
        back = float(np.max((v - path[f]) @ -d))
        xy = path[f] - d * (back + reach - 0.03)
        T_frames.append(make_T(_rz(np.arctan2(d[1], d[0])), [xy[0], xy[1], 0]))
    xy = np.array([T[:2, 3] for T in T_frames])
    if not floor.free(xy, 0.25, ignore=(target.name.split("_")[0],)):
        return None
    return target, T_frames, [np.pi / 2 * f for f in range(F)], 0.45


def _sitter(params, target: Item, pool_by_folder, F):
    model = pool_by_folder[target.shape["folder"]]
    kc = model.keypoints_canonical
    seat_h = float(kc[:4, 2].mean())
    seat_c = kc[:4, :2].mean(0)
    T_world_canon = target.pose(0) @ model.T_mesh_canonical
    # Pelvis a little behind the seat centre, facing the chair's forward (+x).
    T = T_world_canon @ make_T(np.eye(3), [seat_c[0] - 0.08, seat_c[1], 0.0])
    return target, [T] * F, [0.0] * F, seat_h


# ---------------------------------------------------------------- lights, cameras

def sample_lights(rng, room: dict, cfg: dict) -> list[dict]:
    lights = []
    W, D, H = room["width"], room["depth"], room["height"]
    floor = Floor(room, 1)
    for k in range(int(rng.integers(cfg["lights"][0], cfg["lights"][1] + 1))):
        xy = floor.random_point(rng, 0.5)
        for _ in range(20):
            if floor.inside(xy, 0.4):
                break
            xy = floor.random_point(rng, 0.5)
        kelvin = float(rng.uniform(2700, 6500))
        lights.append({"kind": "area", "position": [float(xy[0]), float(xy[1]), H - 0.02],
                       "size": float(rng.uniform(0.3, 1.2)), "kelvin": kelvin, "color": blackbody_rgb(kelvin),
                       "power": float(rng.uniform(*cfg.get("light_power", [150, 600])))})
    return lights


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4,4) T_world_cam in OpenCV axes (x right, y down, z forward) with z toward target."""
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], 1), position)


def intrinsics(hfov_deg: float, width: int, height: int) -> np.ndarray:
    """Square-pixel pinhole; principal point at the image centre in OpenCV pixel-centre
    coordinates (pixel i spans [i - 0.5, i + 0.5])."""
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])


def sample_cameras(rng, room: dict, cfg: dict, targets: list[Item], floor: Floor | None = None) -> list[CameraSpec]:
    """Mounted and free cameras aimed at the targets. `floor`, if given, holds the footprints
    of everything on the floor: a camera stands at least 0.4 m clear of them at every frame,
    so that no person or shelf fills its view from right in front of the lens."""
    cc = cfg["cameras"]
    W_img, H_img = int(cfg["width"]), int(cfg["height"])
    if targets:
        pts = np.concatenate([np.asarray([np.asarray(p)[:3, 3] for p in t.poses]) for t in targets])
        centre = pts.mean(0)
    else:
        centre = np.array([room["width"] / 2, room["depth"] / 2, 0.0])
    centre = np.array([centre[0], centre[1], 0.4])
    floor = floor or Floor(room, 1)
    cams = []
    names = list(SENSORS)
    for k in range(int(cc["mounted"]) + int(cc["free"])):
        mounted = k < int(cc["mounted"])
        sensor = names[int(rng.integers(len(names)))]
        hfov = SENSORS[sensor]
        hfov = float(rng.uniform(*hfov)) if isinstance(hfov, tuple) else float(hfov)
        for _ in range(50):
            yaw = rng.uniform(-np.pi, np.pi)
            if mounted:
                h = rng.uniform(*cc["mounted_height"])
                pitch = np.radians(rng.uniform(*cc["mounted_pitch_deg"]))
                d = (h - centre[2]) / np.tan(pitch)
            else:
                h = rng.uniform(*cc["free_height"])
                d = rng.uniform(*cc["free_distance"])
            d = min(d, _ray_room_dist(floor, centre[:2], yaw) - 0.15)
            if d < 1.0:
                continue
            xy = centre[:2] + d * np.array([np.cos(yaw), np.sin(yaw)])
            if floor.inside(xy, 0.1) and _clear(floor, xy, 0.4) and h < room["height"] - 0.1:
                break
        pos = np.array([xy[0], xy[1], h])
        aim = centre + np.concatenate([rng.normal(0, 0.2, 2), [0]])
        if mounted:  # keep the pitch inside the mounted range even where the room was short
            dist = np.linalg.norm(aim[:2] - pos[:2])
            lo, hi = np.radians(cc["mounted_pitch_deg"])
            pitch = np.clip(np.arctan2(h - aim[2], dist), lo, hi)
            aim = np.array([aim[0], aim[1], h - np.tan(pitch) * dist])
        K = intrinsics(hfov, W_img, H_img)
        cams.append(CameraSpec(f"cam{k}", sensor, K.tolist(), W_img, H_img, _lst(look_at(pos, aim))))
    return cams


def _clear(floor: Floor, xy: np.ndarray, gap: float) -> bool:
    """xy is at least `gap` outside every footprint circle, at every frame."""
    return all(np.linalg.norm(c - xy, axis=1).min() >= r + gap for _, c, r in floor.taken)


def _ray_room_dist(floor: Floor, start: np.ndarray, yaw: float) -> float:
    """Distance from start along yaw until the point leaves the free floor (5 cm steps)."""
    d = np.array([np.cos(yaw), np.sin(yaw)])
    steps = np.arange(0.05, 15, 0.05)
    for s in steps:
        if not floor.inside(start + s * d, 0.0):
            return float(s - 0.05)
    return float(steps[-1])


# ---------------------------------------------------------------- top level

def sample_scene(rng: np.random.Generator, cfg: dict, object_pool: list[ObjectModel], seed: int = -1,
                 cls: str | None = None) -> Scene:
    """Sample a whole scene. cfg: the `scene` section of configs/dataset.yaml."""
    if not object_pool:
        raise ValueError("sample_scene: the object pool is empty")
    F = int(cfg["frames"])
    room = sample_room(rng, cfg)
    floor = Floor(room, F)
    items = room_items(rng, room, cfg)
    items += sample_distractors(rng, floor, cfg)
    targets, meta = sample_targets(rng, floor, cfg, object_pool, F)
    pool_by_folder = {str(m.folder): m for m in object_pool}
    items += targets
    items += sample_people(rng, floor, cfg, targets, meta, pool_by_folder, F)
    world = {"color": blackbody_rgb(float(rng.uniform(5000, 8000))), "strength": float(rng.uniform(0.02, 0.2))}
    return Scene(int(seed), cls or object_pool[0].cls, F, room, items, sample_lights(rng, room, cfg),
                 sample_cameras(rng, room, cfg, targets, floor), world)
